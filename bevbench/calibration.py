"""One camera's calibration record, as stored in ``calibration.json`` and the dataset manifest.

The record is shared by the camera rig (:mod:`bevbench.render.rig`), the CARLA recorder and the dataset
format (:mod:`bevbench.data.format`, which re-exports :func:`camera_calibration` and validates what it
reads back), so it lives below all of them. ``K`` [3,3] is in pixels at the stored image size, ``E`` [4,4]
the camera-to-ego matrix (CARLA's ``Transform.get_matrix``; see ``docs/dataset.md``).
"""
from __future__ import annotations

from typing import Any

import numpy as np


def camera_calibration(K: np.ndarray, E: np.ndarray, width: int, height: int, **extra: Any) -> dict[str, Any]:
    """One camera's calibration entry: K [3,3] for a ``width`` x ``height`` image, E [4,4] camera-to-ego."""
    return {"K": np.asarray(K, float).tolist(), "E": np.asarray(E, float).tolist(), "width": int(width), "height": int(height), **extra}
