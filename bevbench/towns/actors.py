"""Dynamic actors (moving vehicles and pedestrians) at one instant: the record the traffic simulation
(:mod:`bevbench.towns.traffic`) hands to the renderer (:mod:`bevbench.render.actors`) and to the BEV labels
(:mod:`bevbench.towns.footprints`), and the recorder builds from CARLA's actor bounding boxes.

World frame as everywhere (CARLA: x forward, y right, z up, metres; yaw in degrees). An actor is an oriented
box on the ground: centre ``xy``, heading ``yaw``, ``length`` along the heading, ``width`` across, ``height``
above the ground. ``ids`` are stable per actor over a route (the same actor keeps its id from frame to frame).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: Actor kinds (``ActorFrame.kind`` values) and the optional BEV channel each one fills.
VEHICLE, PEDESTRIAN = 0, 1
KIND_CHANNEL = {VEHICLE: "vehicle", PEDESTRIAN: "pedestrian"}
#: The optional dynamic BEV channels, in their canonical order after road, lane, route.
DYNAMIC_CHANNELS = ("vehicle", "pedestrian")


@dataclass
class ActorFrame:
    """N actors at one instant (every array has N rows)."""

    ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))  # [N] stable actor id
    kind: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int8))  # [N] VEHICLE | PEDESTRIAN
    xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # [N,2] world metres, box centre
    yaw: np.ndarray = field(default_factory=lambda: np.zeros(0))  # [N] degrees, heading of the box
    length: np.ndarray = field(default_factory=lambda: np.zeros(0))  # [N] metres along the heading
    width: np.ndarray = field(default_factory=lambda: np.zeros(0))  # [N] metres across
    height: np.ndarray = field(default_factory=lambda: np.zeros(0))  # [N] metres
    color: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.uint8))  # [N,3] body / clothing RGB
    speed: np.ndarray = field(default_factory=lambda: np.zeros(0))  # [N] m/s along the heading
    phase: np.ndarray = field(default_factory=lambda: np.zeros(0))  # [N] walking cycle (radians), 0 for vehicles

    def __len__(self) -> int:
        return int(len(self.ids))

    @classmethod
    def empty(cls) -> "ActorFrame":
        return cls()

    def select(self, mask: np.ndarray) -> "ActorFrame":
        """The actors where ``mask`` [N] bool (or an index array) holds."""
        return ActorFrame(**{k: getattr(self, k)[mask] for k in self.__dataclass_fields__})

    @staticmethod
    def concat(frames: list["ActorFrame"]) -> "ActorFrame":
        frames = [f for f in frames if len(f)]
        if not frames:
            return ActorFrame.empty()
        return ActorFrame(**{k: np.concatenate([getattr(f, k) for f in frames]) for k in ActorFrame.__dataclass_fields__})

    def corners(self) -> np.ndarray:
        """Footprint corners [N,4,2] world metres: front-left, front-right, rear-right, rear-left."""
        c, s = np.cos(np.radians(self.yaw)), np.sin(np.radians(self.yaw))  # [N]
        fwd = np.stack([c, s], -1)  # [N,2] heading unit vector
        right = np.stack([-s, c], -1)  # [N,2] (CARLA is left-handed: y right of x)
        hl, hw = (self.length / 2)[:, None], (self.width / 2)[:, None]  # [N,1]
        pts = [fwd * hl - right * hw, fwd * hl + right * hw, -fwd * hl + right * hw, -fwd * hl - right * hw]
        return self.xy[:, None, :] + np.stack(pts, 1)  # [N,4,2]
