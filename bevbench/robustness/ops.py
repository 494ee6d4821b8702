"""How each corruption of the catalogue changes the input: image filters, sensor failures, calibration errors.

* **Image corruptions** are albumentations transforms (:func:`image_transform`) applied to the RGB uint8
  images at the loaded size inside the loader workers (:class:`ImageCorruptor`). Each camera image of each
  frame gets its own draw, seeded from ``(seed, corruption, town, route, frame, camera)`` and not from the
  severity or the other cameras: the same frame is corrupted identically whatever the worker, the batch or
  the model's camera set, and severity 3 differs from severity 1 only in the strength (same blur direction,
  same fog patches, same noise pattern scaled).
* **Sensor failures** and **calibration errors** change one model's batch (:func:`apply_instance`): a
  black image is the value of RGB 0 in the model's own normalisation (``norm`` = its (mean, std): exactly what the
  loader gives that model for a black JPEG), a removed camera drops its image, K and E; calibration errors change
  only K or E and never the images.
* **The blind reference** is not black: every camera image is the normalisation's mean image, all zeros after
  normalising, as in ``evaluate``'s blind pass (:func:`bevbench.training.module.blind_batch`), so its IoUs are
  those of ``{split}/blind/iou_<channel>`` on the same frames.
"""
from __future__ import annotations

import math
import zlib
from typing import Any, Sequence

import numpy as np
import torch

from bevbench.data.dataset import IMAGENET, Normalisation
from bevbench.geometry import carla_matrix
from bevbench.robustness.catalogue import CATALOGUE, Instance

#: Width (pixels) at which the motion-blur kernels of the catalogue are given (the stored camera width).
REFERENCE_WIDTH = 256


def _crc(text: str) -> int:
    return zlib.crc32(str(text).encode())


def draw_seed(seed: int, *parts: Any) -> int:
    """A 32-bit seed from the benchmark seed and any mix of strings and integers (stable across runs)."""
    words = [int(seed) & 0xFFFFFFFF] + [_crc(p) if isinstance(p, str) else int(p) & 0xFFFFFFFF for p in parts]
    return int(np.random.SeedSequence(words).generate_state(1)[0])


def uniform(seed: int, *parts: Any) -> float:
    """A deterministic U(0, 1) draw for ``parts`` (e.g. a camera of a frame)."""
    return float(np.random.default_rng(draw_seed(seed, *parts)).random())


# ----------------------------------------------------------------------------------------------- image
def _odd(k: float) -> int:
    k = max(3, int(round(k)))
    return k if k % 2 else k + 1


def image_transform(name: str, severity: int, width: int = REFERENCE_WIDTH):
    """The albumentations ``Compose`` of image corruption ``name`` at ``severity`` for images ``width`` wide."""
    import albumentations as A

    v = CATALOGUE[name].level(severity)
    if name == "motion-blur":
        k = _odd(v * width / REFERENCE_WIDTH)
        t = A.MotionBlur(blur_limit=(k, k), allow_shifted=False, p=1.0)
    elif name == "color-quant":
        t = A.Posterize(num_bits=(int(v), int(v)), p=1.0)
    elif name == "bright":
        t = A.RandomBrightnessContrast(brightness_limit=(v, v), contrast_limit=(0.0, 0.0), brightness_by_max=True, p=1.0)
    elif name == "dark":
        t = A.MultiplicativeNoise(multiplier=(v, v), per_channel=False, elementwise=False, p=1.0)
    elif name == "fog":
        t = A.RandomFog(fog_coef_range=(v, v), alpha_coef=0.12, p=1.0)
    elif name == "snow":
        t = A.RandomSnow(snow_point_range=(v, v), brightness_coeff=2.0, method="texture", p=1.0)
    elif name == "jpeg":
        t = A.ImageCompression(compression_type="jpeg", quality_range=(int(v), int(v)), p=1.0)
    elif name == "gaussian-noise":
        t = A.GaussNoise(std_range=(v, v), mean_range=(0.0, 0.0), per_channel=True, p=1.0)
    else:
        raise ValueError(f"{name!r} is not an image corruption")
    return A.Compose([t])


class ImageCorruptor:
    """Applies one image corruption at one severity to the camera images of a frame (picklable, for workers).

    ``__call__(images [N,H,W,3] uint8 RGB, cameras, town, route, frame) -> [N,H,W,3] uint8``.
    """

    def __init__(self, name: str, severity: int, seed: int = 0):
        self.name, self.severity, self.seed = name, int(severity), int(seed)
        self._compose: dict[int, Any] = {}

    def __getstate__(self) -> dict[str, Any]:
        return {"name": self.name, "severity": self.severity, "seed": self.seed, "_compose": {}}

    def transform(self, width: int):
        if width not in self._compose:
            self._compose[width] = image_transform(self.name, self.severity, width)
        return self._compose[width]

    def __call__(self, images: np.ndarray, cameras: Sequence[str], town: str, route: int, frame: int) -> np.ndarray:
        out = np.empty_like(images)
        compose = self.transform(int(images.shape[2]))
        for n, cam in enumerate(cameras):
            compose.set_random_seed(draw_seed(self.seed, self.name, town, int(route), int(frame), cam))
            out[n] = compose(image=np.ascontiguousarray(images[n]))["image"]
        return out


# ----------------------------------------------------------------------------------------------- sensor
def black_image(height: int, width: int, dtype=torch.float32, norm: Normalisation = IMAGENET) -> torch.Tensor:
    """The model input of an all-black RGB image under ``norm`` = (mean, std), [3,H,W] (``(0 - mean) / std`` per
    channel)."""
    value = -torch.tensor(norm[0], dtype=torch.float64) / torch.tensor(norm[1], dtype=torch.float64)
    return value.to(dtype).view(3, 1, 1).expand(3, height, width)


def lost_mask(seed: int, p: float, towns: Sequence[str], routes: Sequence[int], frames: Sequence[int],
              cameras: Sequence[str]) -> np.ndarray:
    """bool [B,N]: camera n of frame b is lost (black) with probability ``p``. The draw u of a (frame,
    camera) does not depend on p (lost when u < p), so a camera lost at p is also lost at any larger p."""
    u = np.array([[uniform(seed, "frame-lost", t, int(r), int(f), c) for c in cameras]
                  for t, r, f in zip(towns, routes, frames)], dtype=np.float64).reshape(len(frames), len(cameras))
    return u < float(p)


def blacken(images: torch.Tensor, mask: torch.Tensor | np.ndarray, norm: Normalisation = IMAGENET) -> torch.Tensor:
    """A copy of ``images`` [B,N,3,H,W] (normalised with ``norm``) with the cameras of bool ``mask`` [B,N] black."""
    mask = torch.as_tensor(np.asarray(mask), dtype=torch.bool)
    out = images.clone()
    if mask.any():
        out[mask.to(images.device)] = black_image(*images.shape[-2:], dtype=images.dtype, norm=norm).to(images.device)
    return out


def blind_images(images: torch.Tensor) -> torch.Tensor:
    """The blind reference's images: every camera the normalisation's mean image, i.e. zeros [B,N,3,H,W] (what
    ``evaluate``'s blind pass feeds, :func:`bevbench.training.module.blind_batch`), whatever the normalisation."""
    return torch.zeros_like(images)


# ----------------------------------------------------------------------------------------------- calibration
def yaw_rotation(deg: float) -> np.ndarray:
    """3x3 rotation about the ego z axis by ``deg`` (CARLA yaw convention, :func:`geometry.carla_matrix`)."""
    return carla_matrix(0.0, 0.0, 0.0, 0.0, float(deg), 0.0)[:3, :3]


def camera_sign(seed: int, name: str, camera: str) -> float:
    """+1 or -1, fixed per camera (a calibration error is persistent, not per frame)."""
    return 1.0 if uniform(seed, name, "sign", camera) < 0.5 else -1.0


def camera_direction(seed: int, camera: str) -> np.ndarray:
    """A unit 3D vector, fixed per camera, uniform on the sphere."""
    v = np.random.default_rng(draw_seed(seed, "extrinsic-translation", "direction", camera)).normal(size=3)
    return v / np.linalg.norm(v)


def yaw_error(E: torch.Tensor, cameras: Sequence[str], deg: float, seed: int = 0) -> torch.Tensor:
    """E [...,N,4,4] with each camera's rotation yawed by +-``deg`` about the ego z axis (centre kept)."""
    out = E.clone()
    for n, cam in enumerate(cameras):
        Rz = torch.as_tensor(yaw_rotation(camera_sign(seed, "extrinsic-yaw", cam) * deg), dtype=E.dtype, device=E.device)
        out[..., n, :3, :3] = Rz @ E[..., n, :3, :3]
    return out


def translation_error(E: torch.Tensor, cameras: Sequence[str], metres: float, seed: int = 0) -> torch.Tensor:
    """E [...,N,4,4] with each camera centre moved by ``metres`` in its fixed random direction."""
    out = E.clone()
    for n, cam in enumerate(cameras):
        out[..., n, :3, 3] = E[..., n, :3, 3] + torch.as_tensor(metres * camera_direction(seed, cam), dtype=E.dtype, device=E.device)
    return out


def horizontal_fov(K: np.ndarray | torch.Tensor) -> float:
    """Horizontal FOV (degrees) of a K whose principal point is the image centre (width = 2 cx)."""
    fx, cx = float(K[0, 0]), float(K[0, 2])
    return math.degrees(2.0 * math.atan(cx / fx))


def fov_error(K: torch.Tensor, cameras: Sequence[str], deg: float, seed: int = 0) -> torch.Tensor:
    """K [...,N,3,3] of a horizontal FOV +-``deg`` off the true one (focal lengths scaled, centre kept)."""
    signs = torch.tensor([camera_sign(seed, "intrinsic-fov", c) for c in cameras], dtype=torch.float64, device=K.device)  # [N]
    fx, cx = K[..., 0, 0].double(), K[..., 0, 2].double()  # [...,N]
    half = torch.atan(cx / fx)  # [...,N] half the true FOV (radians)
    new_half = half + signs * math.radians(deg) / 2.0
    scale = (torch.tan(half) / torch.tan(new_half)).to(K.dtype)  # [...,N]
    out = K.clone()
    out[..., 0, 0] = K[..., 0, 0] * scale
    out[..., 1, 1] = K[..., 1, 1] * scale
    return out


# ----------------------------------------------------------------------------------------------- per model
def apply_instance(batch: dict[str, Any], cameras: Sequence[str], inst: Instance, seed: int = 0,
                   norm: Normalisation = IMAGENET) -> dict[str, Any]:
    """The model batch (float images ``[B,N,3,H,W]`` of ``cameras``, normalised with ``norm`` = the model's
    (mean, std)) under a sensor or calibration instance or the blind reference; image and scene corruptions
    (already in the images) and ``clean`` return ``batch`` itself. Only the changed tensors are copies."""
    name = inst.corruption
    if name == "blind":  # the blind reference: every camera the mean image (zeros), as evaluate's blind pass
        return dict(batch, images=blind_images(batch["images"]))
    if name not in CATALOGUE or CATALOGUE[name].group in ("image", "scene"):
        return batch
    level = CATALOGUE[name].level(inst.severity)
    out = dict(batch)
    if name == "camera-crash":
        mask = np.zeros(batch["images"].shape[:2], bool)
        mask[:, [cameras.index(c) for c in inst.variant]] = True
        out["images"] = blacken(batch["images"], mask, norm)
    elif name == "frame-lost":
        out["images"] = blacken(batch["images"], lost_mask(seed, level, batch["town"], batch["route"], batch["frame"], cameras), norm)
    elif name == "camera-removed":
        keep = torch.tensor([i for i, c in enumerate(cameras) if c not in inst.variant], device=batch["images"].device)
        for k in ("images", "intrinsics", "extrinsics"):
            out[k] = batch[k].index_select(1, keep)
    elif name == "extrinsic-yaw":
        out["extrinsics"] = yaw_error(batch["extrinsics"], cameras, level, seed)
    elif name == "extrinsic-translation":
        out["extrinsics"] = translation_error(batch["extrinsics"], cameras, level, seed)
    elif name == "intrinsic-fov":
        out["intrinsics"] = fov_error(batch["intrinsics"], cameras, level, seed)
    return out
