"""Rain streaks in post-processing (forced rain, ``Conditions.rain`` > 0; see :mod:`bevbench.render.conditions`).

albumentations' ``RandomRain`` draws the streaks (grey slanted lines, a light blur of the whole image as the
wet lens and the water in the air soften it, and a brightness drop), seeded per frame and camera from
``Conditions.frame_seed``: the same frame always gets the same rain, different frames and cameras different
rain. The precipitation picks the density (albumentations' rain types: drizzle below 0.25, default, heavy
from 0.5, torrential from 0.95), the wind the slant; the streak length scales with the image height
(1/12 of it). RandomRain adds the streak colour (:data:`STREAK_RGB`) to the image, so streaks are
translucent: bright over a dark road, faint over the sky.
"""
from __future__ import annotations

import functools
import zlib

import numpy as np

STREAK_RGB = (92, 94, 100)  # added (not painted) by RandomRain, then blurred 3 x 3: translucent streaks


def rain_type(rain: float) -> str:
    """albumentations ``RandomRain.rain_type`` of a precipitation ``rain`` in (0, 1]."""
    return "torrential" if rain >= 0.95 else "heavy" if rain >= 0.5 else "default" if rain >= 0.25 else "drizzle"


@functools.lru_cache(maxsize=32)
def _compose(kind: str, height: int, slant: int):
    import albumentations as A

    length = max(4, height // 12)
    t = A.RandomRain(slant_range=(slant - 2, slant + 2), drop_length=length, drop_width=1, drop_color=STREAK_RGB,
                     blur_value=3, brightness_coefficient=0.92, rain_type=kind, p=1.0)
    return A.Compose([t])


def add_rain(img: np.ndarray, rain: float, wind: float, frame_seed: int, camera: str) -> np.ndarray:
    """``img`` RGB uint8 [H,W,3] with rain streaks of precipitation ``rain`` in (0, 1] and ``wind`` in
    [0, 1] (slant up to 12 px per streak), drawn from ``(frame_seed, camera)``."""
    compose = _compose(rain_type(rain), int(img.shape[0]), int(round(12 * wind)))
    compose.set_random_seed((int(frame_seed) ^ zlib.crc32(camera.encode())) & 0x7FFFFFFF)
    return compose(image=img)["image"]  # [H,W,3] uint8
