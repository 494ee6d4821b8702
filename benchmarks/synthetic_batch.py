"""The synthetic batch the model and training benchmarks time (imports only numpy, torch and bevbench's config and
geometry, so the GPU check path needs no mlflow, carla or albumentations)."""
from __future__ import annotations


def synthetic_batch(cfg, n_cameras: int, batch: int, seed: int = 0) -> dict:
    """A batch dict of the preset's shapes: random normalised images, the rig's K (loader size) and E, random targets."""
    import numpy as np
    import torch

    from bevbench.config import CAMERA_LAYOUTS
    from bevbench.geometry import carla_matrix, intrinsics_from_fov

    H, W = int(cfg.loader.image_height), int(cfg.loader.image_width)
    rig = {c.name: c for c in cfg.rig}
    cams = [rig[name] for name in CAMERA_LAYOUTS[n_cameras]]
    K = torch.tensor(np.stack([intrinsics_from_fov(c.fov, W, H) for c in cams]), dtype=torch.float32)  # [N,3,3]
    E = torch.tensor(np.stack([carla_matrix(c.x, c.y, c.z, c.pitch, c.yaw, c.roll) for c in cams]), dtype=torch.float32)
    g = torch.Generator().manual_seed(seed)
    h, w = int(cfg.bev.height), int(cfg.bev.width)
    return {
        "images": torch.randn(batch, n_cameras, 3, H, W, generator=g),
        "intrinsics": K.expand(batch, -1, -1, -1).clone(),
        "extrinsics": E.expand(batch, -1, -1, -1).clone(),
        "trajectory": (torch.rand(batch, 1, h, w, generator=g) > 0.97).float(),
        "bev": (torch.rand(batch, 3, h, w, generator=g) > 0.5).float(),
    }
