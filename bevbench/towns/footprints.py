"""Dynamic BEV channels: actor footprints (:class:`~bevbench.towns.actors.ActorFrame`) in the ego's BEV grid.

``actor_channels(actors, pose, grid, channels)`` -> uint8 {0,1} [len(channels), H, W] for the optional channels
``vehicle`` and ``pedestrian`` (each the union of that kind's oriented footprints at the frame's time). A pixel
is on when a footprint covers more than half of it (``cv2.fillPoly`` on a grid ``SUPER`` times finer, then the
area mean: ``fillPoly`` alone also sets every pixel its outline touches), so a 1.8 m wide car is 9 px wide at
0.2 m/px; the pixel under an actor's centre is always on, so a pedestrian does not vanish on a coarse grid.
"""
from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np

from bevbench.geometry import BevGrid, world_to_ego_xy
from bevbench.towns.actors import KIND_CHANNEL, ActorFrame

SHIFT = 4  # sub-pixel bits of the polygon vertices given to cv2.fillPoly
SUPER = 4  # supersampling factor of the coverage


def actor_channels(actors: ActorFrame | None, pose: dict[str, float], grid: BevGrid, channels: Sequence[str]) -> np.ndarray:
    """uint8 {0,1} [len(channels), grid.height, grid.width]: the footprints of each channel's actor kind."""
    out = np.zeros((len(channels), grid.height, grid.width), np.uint8)
    if actors is None or not len(actors):
        return out
    corners = actors.corners().reshape(-1, 2)  # [4N,2] world metres
    ego = world_to_ego_xy(corners, float(pose["x"]), float(pose["y"]), float(pose["yaw"]))  # [4N,2]
    rc = grid.ego_to_pixel(ego).reshape(-1, 4, 2)  # [N,4,2] (row, col), pixel centres at integers
    fine = (rc[..., ::-1] + 0.5) * SUPER - 0.5  # [N,4,2] (x=col, y=row) on the fine grid, centres at integers
    pts = np.round(fine * (1 << SHIFT)).astype(np.int32)  # [N,4,2] fixed point for OpenCV
    canvas = np.zeros((grid.height * SUPER, grid.width * SUPER), np.float32)  # [SH,SW]
    for ci, name in enumerate(channels):
        kinds = [k for k, ch in KIND_CHANNEL.items() if ch == name]
        if not kinds:
            raise ValueError(f"{name!r} is not a dynamic channel (have {sorted(KIND_CHANNEL.values())})")
        sel = np.isin(actors.kind, kinds)
        if sel.any():
            canvas[:] = 0
            cv2.fillPoly(canvas, list(pts[sel]), 1.0, lineType=cv2.LINE_8, shift=SHIFT)
            cover = cv2.resize(canvas, (grid.width, grid.height), interpolation=cv2.INTER_AREA)  # [H,W] covered fraction
            out[ci] = cover > 0.5
            centre = np.floor(rc[sel].mean(1) + 0.5).astype(np.int64)  # [n,2] (row, col) pixel under each centre
            ok = (centre[:, 0] >= 0) & (centre[:, 0] < grid.height) & (centre[:, 1] >= 0) & (centre[:, 1] < grid.width)
            out[ci][centre[ok, 0], centre[ok, 1]] = 1
    return out
