"""Synthetic datasets in format v1 for loader tests and the loading benchmark (no renderer needed).

Images are smooth multi-scale noise plus a vertical gradient, cropped from a per-camera canvas at a moving
offset, so JPEG sizes are realistic (about 14 KB at 256 x 144, quality 90) and consecutive frames differ. BEV
targets are a curved road band with lane lines and a route strip; the trajectory raster has sparse discs along
the route. With ``bev.channels`` holding ``vehicle`` / ``pedestrian`` the frames carry those channels too: boxes
moving along the road (vehicles) and beside it (pedestrians). Calibration is the real rig's (``config.default_rig``): K from FOV, E from the CARLA pose.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import pandas as pd

from bevbench.config import BevConfig, CameraConfig, default_rig
from bevbench.data import format as fmt
from bevbench.geometry import carla_matrix, intrinsics_from_fov


def noise_canvas(height: int, width: int, rng: np.random.Generator) -> np.ndarray:
    """Smooth RGB noise uint8 [height,width,3]: octaves at 64, 16, 4 and 1 px plus a top-to-bottom gradient."""
    acc = np.zeros((height, width, 3), np.float32)
    for scale, amp in ((64, 90.0), (16, 45.0), (4, 20.0), (1, 8.0)):
        small = rng.normal(0.0, 1.0, (max(2, height // scale), max(2, width // scale), 3)).astype(np.float32)
        acc += amp * cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC)
    acc += np.linspace(60.0, -40.0, height, dtype=np.float32)[:, None, None]
    return np.clip(acc + 128.0, 0, 255).astype(np.uint8)


def synthetic_bev(h: int, w: int, t: float) -> tuple[np.ndarray, np.ndarray]:
    """(bev uint8 {0,1} [3,h,w] road/lane/route, trajectory uint8 {0,1} [h,w]) for a road curving with ``t``."""
    rows = np.arange(h)
    centre = w / 2 + (w / 6) * np.sin(t + rows / h * np.pi)  # road centre column per row
    half = w / 8
    road = np.zeros((h, w), np.uint8)
    lane = np.zeros((h, w), np.uint8)
    route = np.zeros((h, w), np.uint8)
    left = np.stack([centre - half, rows], -1).astype(np.int32)
    right = np.stack([centre + half, rows], -1).astype(np.int32)[::-1]
    cv2.fillPoly(road, [np.concatenate([left, right])], 1)
    cv2.polylines(lane, [np.stack([centre, rows], -1).astype(np.int32)], False, 1, 1)
    cv2.polylines(route, [np.stack([centre + half / 2, rows], -1).astype(np.int32)], False, 1, max(1, w // 48))
    traj = np.zeros((h, w), np.uint8)
    for r in range(h - 1, 0, -max(4, h // 10)):
        cv2.circle(traj, (int(centre[r] + half / 2), int(r)), max(1, w // 64), 1, -1)
    return np.stack([road, lane, route]), traj


def synthetic_actors(h: int, w: int, t: float, channels: Sequence[str]) -> np.ndarray:
    """The dynamic channels of ``channels`` (those after road, lane, route) uint8 {0,1} [K,h,w] for time ``t``:
    vehicles are boxes moving along the road of :func:`synthetic_bev`, pedestrians small boxes beside it."""
    rows = np.arange(h)
    centre = w / 2 + (w / 6) * np.sin(t + rows / h * np.pi)  # same road as synthetic_bev
    half = w / 8
    out = []
    for name in list(channels)[3:]:
        m = np.zeros((h, w), np.uint8)
        if name == "vehicle":
            size = (max(2, w // 24), max(3, h // 10))  # half width, half length (px)
            offsets, side = (0.15, 0.55), -half / 2
        else:
            size = (max(1, w // 64), max(1, h // 64))
            offsets, side = (0.3, 0.8), half * 1.4
        for off in offsets:
            r = int(((off + 0.07 * t) % 1.0) * (h - 1))
            cx = int(centre[r] + side)
            cv2.rectangle(m, (cx - size[0], r - size[1]), (cx + size[0], r + size[1]), 1, -1)
        out.append(m)
    return np.stack(out) if out else np.zeros((0, h, w), np.uint8)


def rig_calibration(rig: Sequence[CameraConfig]) -> dict[str, dict]:
    """calibration.json entries for a rig (K at each camera's own width x height, E camera-to-ego)."""
    return {
        c.name: fmt.camera_calibration(
            intrinsics_from_fov(c.fov, c.width, c.height), carla_matrix(c.x, c.y, c.z, c.pitch, c.yaw, c.roll), c.width, c.height
        )
        for c in rig
    }


def write_synthetic_dataset(
    root: str | Path,
    routes: Sequence[tuple[str, int]],
    frames_per_route: int,
    *,
    rig: Sequence[CameraConfig] | None = None,
    bev: BevConfig | None = None,
    segments: Sequence[str] | None = None,
    jpeg_quality: int = 90,
    seed: int = 0,
    images: dict[str, np.ndarray] | None = None,
) -> Path:
    """Write a complete format-v1 dataset (manifest, per route calibration, frames, index). Returns ``root``.

    The frames store the BEV channels ``bev.channels`` (the manifest's ``bev_channels``).

    ``segments`` gives the label of frame k (cycled); default all ``straight``. ``images`` (camera ->
    RGB uint8 [H,W,3]) replaces the noise crops with fixed images on every frame (tests).
    """
    root = Path(root)
    rig = list(rig) if rig is not None else default_rig()
    bev = bev or BevConfig()
    rng = np.random.default_rng(seed)
    canvases = {c.name: noise_canvas(3 * c.height, 3 * c.width, rng) for c in rig} if images is None else {}
    labels = list(segments) if segments else ["straight"]
    fmt.write_manifest(
        root,
        {
            "source": "synthetic",
            "bev": {"height": bev.height, "width": bev.width, "resolution": bev.resolution, "ego_offset_px": bev.ego_offset_px},
            **(fmt.bev_channels_meta(bev.channels) if list(bev.channels) != list(fmt.CHANNELS) else {}),  # absent: the three
            "rig": [vars(c).copy() for c in rig],
            "splits": {"synthetic": [[t, int(r)] for t, r in routes]},
        },
    )
    for town, rid in routes:
        rdir = fmt.route_dir(root, town, rid)
        fmt.write_calibration(rdir, rig_calibration(rig))
        rows, sums = [], {}
        for k in range(frames_per_route):
            if images is None:
                frame_images = {}
                for c in rig:
                    cv = canvases[c.name]
                    y = int(rng.integers(0, cv.shape[0] - c.height + 1))
                    x = int(rng.integers(0, cv.shape[1] - c.width + 1))
                    frame_images[c.name] = cv[y : y + c.height, x : x + c.width]
            else:
                frame_images = images
            b, traj = synthetic_bev(bev.height, bev.width, 0.3 * k + rid)
            if len(bev.channels) > 3:
                b = np.concatenate([b, synthetic_actors(bev.height, bev.width, 0.3 * k + rid, bev.channels)])  # [C,h,w]
            fmt.write_frame(rdir, k, frame_images, b, traj, jpeg_quality=jpeg_quality, checksums=sums)
            rows.append({"frame": k, "x": float(k), "y": 0.0, "z": 0.0, "pitch": 0.0, "yaw": 0.0, "roll": 0.0, "s_m": float(k), "segment": labels[k % len(labels)]})
        fmt.write_index(rdir, pd.DataFrame(rows), checksums=sums)
    return root
