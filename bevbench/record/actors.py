"""Server actors -> :class:`~bevbench.towns.actors.ActorFrame`: the moving vehicles and pedestrians of a recorded
frame, as the generator's traffic hands them to the BEV labels (:func:`bevbench.towns.footprints.actor_channels`).

Works on anything shaped like a ``carla.Actor`` (``id``, ``type_id``, ``attributes``, ``bounding_box``,
``get_transform()``, ``get_velocity()``), so the tests feed it plain objects. CARLA's ``bounding_box`` is in the
actor's own frame: ``extent`` holds the half sizes (metres) and ``location`` the box centre's offset from the
actor origin (x forward, y right, z up); a vehicle's origin is its rear-axle-ish pivot on the ground, so the
offset matters (about 0.0-0.3 m forward on CARLA's cars). The footprint is the box rotated by the actor's yaw
(the box's own ``rotation`` is zero for every CARLA vehicle and walker, and pitch and roll are ignored: the BEV
is a top view).
"""
from __future__ import annotations

import math
from typing import Any, Iterable

import numpy as np

from bevbench.geometry import BevGrid
from bevbench.towns.actors import DYNAMIC_CHANNELS, PEDESTRIAN, VEHICLE, ActorFrame
from bevbench.towns.footprints import actor_channels

#: Colour of an actor without a ``color`` attribute (CARLA's walkers, a few vehicles): mid grey.
DEFAULT_COLOR = (128, 128, 128)


def _color(actor: Any) -> tuple[int, int, int]:
    """``attributes["color"]`` (CARLA: ``"R,G,B"``) -> RGB, :data:`DEFAULT_COLOR` when absent or malformed."""
    text = (getattr(actor, "attributes", None) or {}).get("color")
    try:
        rgb = tuple(int(v) for v in str(text).split(","))
    except ValueError:
        return DEFAULT_COLOR
    return rgb if len(rgb) == 3 and all(0 <= v <= 255 for v in rgb) else DEFAULT_COLOR  # type: ignore[return-value]


def actor_row(actor: Any) -> tuple[float, ...]:
    """One actor -> (centre x, centre y, yaw deg, length, width, height, speed m/s) in the world frame."""
    t = actor.get_transform()
    bb = actor.bounding_box
    yaw = float(t.rotation.yaw)
    c, s = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
    ox, oy = float(bb.location.x), float(bb.location.y)  # box centre in the actor frame (x forward, y right)
    x = float(t.location.x) + ox * c - oy * s  # forward (c, s), right (-s, c): CARLA is left-handed
    y = float(t.location.y) + ox * s + oy * c
    v = actor.get_velocity()
    speed = float(v.x) * c + float(v.y) * s  # along the heading
    e = bb.extent
    return x, y, yaw, 2.0 * float(e.x), 2.0 * float(e.y), 2.0 * float(e.z), speed


def actor_frame(vehicles: Iterable[Any], walkers: Iterable[Any], exclude_ids: Iterable[int] = ()) -> ActorFrame:
    """The server's vehicles and pedestrians (``world.get_actors().filter('vehicle.*')`` and
    ``'walker.pedestrian.*'``), except ``exclude_ids`` (the ego), as one :class:`ActorFrame` (vehicles first)."""
    skip = {int(i) for i in exclude_ids}
    rows, ids, kinds, colors = [], [], [], []
    for kind, actors in ((VEHICLE, vehicles), (PEDESTRIAN, walkers)):
        for a in actors:
            if int(a.id) in skip:
                continue
            rows.append(actor_row(a))
            ids.append(int(a.id))
            kinds.append(kind)
            colors.append(_color(a))
    if not rows:
        return ActorFrame.empty()
    arr = np.asarray(rows, np.float64)  # [N,7] x, y, yaw, length, width, height, speed
    return ActorFrame(
        ids=np.asarray(ids, np.int32),  # [N]
        kind=np.asarray(kinds, np.int8),  # [N]
        xy=arr[:, 0:2].copy(),  # [N,2]
        yaw=arr[:, 2].copy(),
        length=arr[:, 3].copy(),
        width=arr[:, 4].copy(),
        height=arr[:, 5].copy(),
        color=np.asarray(colors, np.uint8).reshape(-1, 3),  # [N,3]
        speed=arr[:, 6].copy(),
        phase=np.zeros(len(rows)),
    )


def dynamic_channels(channels: Iterable[str]) -> list[str]:
    """The dynamic channels (``vehicle``, ``pedestrian``) of a ``bev.channels`` list, in its order."""
    return [c for c in channels if c in DYNAMIC_CHANNELS]


def with_actor_channels(bev: np.ndarray, actors: ActorFrame, pose: dict[str, float], grid: BevGrid, channels: list[str]) -> np.ndarray:
    """The study's BEV targets [3,H,W] followed by the footprints of ``actors`` for ``channels`` ->
    uint8 [3 + len(channels), H, W], seen from the ego at ``pose`` (world x, y metres, yaw degrees)."""
    dyn = actor_channels(actors, pose, grid, channels)  # [D,H,W]
    return np.concatenate([np.asarray(bev, np.uint8), dyn], axis=0)  # [3+D,H,W]
