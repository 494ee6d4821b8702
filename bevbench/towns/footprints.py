"""Dynamic BEV channels: actor footprints (:class:`~bevbench.towns.actors.ActorFrame`) in the ego's BEV grid.

``actor_channels(actors, pose, grid, channels)`` -> uint8 {0,1} [len(channels), H, W] for the optional channels
``vehicle`` and ``pedestrian`` (each the union of that kind's oriented footprints at the frame's time). A pixel
is on when its centre lies inside a footprint (``cv2.fillPoly`` with sub-pixel vertices), the same rule as the
static layers, so a 1.8 m wide car is 9 px wide at 0.2 m/px.
"""
from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np

from bevbench.geometry import BevGrid, world_to_ego_xy
from bevbench.towns.actors import KIND_CHANNEL, ActorFrame

SHIFT = 4  # sub-pixel bits of the polygon vertices given to cv2.fillPoly


def actor_channels(actors: ActorFrame | None, pose: dict[str, float], grid: BevGrid, channels: Sequence[str]) -> np.ndarray:
    """uint8 {0,1} [len(channels), grid.height, grid.width]: the footprints of each channel's actor kind."""
    out = np.zeros((len(channels), grid.height, grid.width), np.uint8)
    if actors is None or not len(actors):
        return out
    corners = actors.corners().reshape(-1, 2)  # [4N,2] world metres
    ego = world_to_ego_xy(corners, float(pose["x"]), float(pose["y"]), float(pose["yaw"]))  # [4N,2]
    rc = grid.ego_to_pixel(ego).reshape(-1, 4, 2)  # [N,4,2] (row, col), pixel centres at integers
    pts = np.round(rc[..., ::-1] * (1 << SHIFT)).astype(np.int32)  # [N,4,2] (x=col, y=row) for OpenCV
    for ci, name in enumerate(channels):
        kinds = [k for k, ch in KIND_CHANNEL.items() if ch == name]
        if not kinds:
            raise ValueError(f"{name!r} is not a dynamic channel (have {sorted(KIND_CHANNEL.values())})")
        sel = np.isin(actors.kind, kinds)
        if sel.any():
            cv2.fillPoly(out[ci], list(pts[sel]), 1, lineType=cv2.LINE_8, shift=SHIFT)
    return out
