"""The camera rig: pinhole cameras rigidly mounted on the ego, with K from FOV and E from the CARLA pose.

A rig is built from ``config.rig`` (a list of :class:`bevbench.config.CameraConfig`). Each camera's
intrinsics are ``f = w / (2 tan(fov / 2))``, ``c = (w / 2, h / 2)`` (:func:`bevbench.geometry.intrinsics_from_fov`)
and its extrinsics E is the 4x4 camera-to-ego matrix of CARLA's ``Transform.get_matrix``
(:func:`bevbench.geometry.carla_matrix`); projection goes through the UE4 -> OpenCV axis swap.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Iterable

import numpy as np

from bevbench.calibration import camera_calibration
from bevbench.config import CameraConfig
from bevbench.errors import BevbenchError
from bevbench.geometry import carla_matrix, intrinsics_from_fov, pixel_rays_ego, project_points


@dataclass(frozen=True)
class Camera:
    """One rig camera: ``K`` [3,3] (pixels), ``E`` [4,4] camera-to-ego (metres), image ``width`` x ``height``."""

    name: str
    width: int
    height: int
    fov: float  # horizontal, degrees
    pose: tuple[float, float, float, float, float, float]  # x, y, z (m), pitch, yaw, roll (deg) relative to the ego
    K: np.ndarray = field(repr=False)
    E: np.ndarray = field(repr=False)

    @classmethod
    def from_config(cls, cam: CameraConfig) -> "Camera":
        """Build from a :class:`CameraConfig` (no validation; see :func:`build_rig`)."""
        pose = (float(cam.x), float(cam.y), float(cam.z), float(cam.pitch), float(cam.yaw), float(cam.roll))
        K = intrinsics_from_fov(float(cam.fov), int(cam.width), int(cam.height))
        E = carla_matrix(*pose)
        return cls(cam.name, int(cam.width), int(cam.height), float(cam.fov), pose, K, E)

    @property
    def centre_ego(self) -> np.ndarray:
        """Camera centre [3] in the ego frame (metres)."""
        return self.E[:3, 3].copy()

    def rays_ego(self) -> tuple[np.ndarray, np.ndarray]:
        """Unit rays [H,W,3] through every pixel centre in the ego frame, and the camera centre [3]."""
        return pixel_rays_ego(self.K, self.E, self.width, self.height)

    def project(self, points_ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ego points [N,3] (metres) -> pixels [N,2] (u, v) and depth [N] (metres along the optical axis)."""
        return project_points(points_ego, self.K, self.E)

    def ego_to_cv(self) -> np.ndarray:
        """3x4 matrix taking homogeneous ego points to the OpenCV camera frame (x right, y down, z forward)."""
        from bevbench.geometry import UE4_TO_OPENCV

        inv = np.linalg.inv(self.E)
        return UE4_TO_OPENCV @ inv[:3, :]

    def calibration(self) -> dict[str, Any]:
        """The camera's ``calibration.json`` entry (K, E, size, plus the pose and FOV it came from)."""
        x, y, z, pitch, yaw, roll = self.pose
        return camera_calibration(
            self.K, self.E, self.width, self.height, fov=self.fov, x=x, y=y, z=z, pitch=pitch, yaw=yaw, roll=roll
        )


def build_rig(cameras: Iterable[CameraConfig], *, source: str = "config") -> list[Camera]:
    """Validate camera configs and build the rig (list of :class:`Camera`, in config order).

    Bad values (empty or duplicate names, non-positive sizes, FOV outside (0, 180) degrees, non-finite poses)
    raise :class:`BevbenchError` naming ``source`` and the field ``rig[i].<key>``.
    """
    rig: list[Camera] = []
    seen: set[str] = set()
    for i, cam in enumerate(cameras):
        where = f"rig[{i}]"
        if not isinstance(cam.name, str) or not cam.name or "/" in cam.name or cam.name.startswith("."):
            raise BevbenchError(f"camera name {cam.name!r} is not a valid folder name", path=source, field=f"{where}.name")
        if cam.name in seen:
            raise BevbenchError(f"duplicate camera name {cam.name!r}", path=source, field=f"{where}.name")
        seen.add(cam.name)
        for key in ("width", "height"):
            value = getattr(cam, key)
            if not isinstance(value, int) or isinstance(value, bool) or value < 8:
                raise BevbenchError(f"{key} must be an integer >= 8 pixels, got {value!r}", path=source, field=f"{where}.{key}")
        if not (isinstance(cam.fov, (int, float)) and 1.0 <= float(cam.fov) <= 170.0):
            raise BevbenchError(f"fov must be in [1, 170] degrees, got {cam.fov!r}", path=source, field=f"{where}.fov")
        for key in ("x", "y", "z", "pitch", "yaw", "roll"):
            value = getattr(cam, key)
            if not isinstance(value, (int, float)) or not math.isfinite(float(value)):
                raise BevbenchError(f"must be a finite number, got {value!r}", path=source, field=f"{where}.{key}")
        if not (0.05 <= float(cam.z) <= 10.0):
            raise BevbenchError(f"camera height must be in [0.05, 10] m above the ground, got {cam.z!r}", path=source, field=f"{where}.z")
        rig.append(Camera.from_config(cam))
    if not rig:
        raise BevbenchError("the rig has no cameras", path=source, field="rig")
    return rig


def rig_calibration(rig: list[Camera]) -> dict[str, dict[str, Any]]:
    """``{camera name: calibration entry}`` in rig order, for :func:`bevbench.data.format.write_calibration`."""
    return {cam.name: cam.calibration() for cam in rig}
