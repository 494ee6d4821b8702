"""The last stage: the forced scene effects (night, rain), then exposure and a mild lens vignette, one
``cv2.multiply`` per image with a fixed per-pixel gain."""
from __future__ import annotations

import cv2
import numpy as np


def vignette_gain(width: int, height: int) -> np.ndarray:
    """Per-pixel lens vignette gain as uint8 x 1/255 [H,W,3]: 1 - 0.16 r^2, r the distance from the image
    centre in half image widths."""
    w, h = width, height
    yy, xx = np.meshgrid((np.arange(h) + 0.5 - h / 2) / (w / 2), (np.arange(w) + 0.5 - w / 2) / (w / 2), indexing="ij")
    vig = np.round(255.0 * (1.0 - 0.16 * (xx**2 + yy**2))).astype(np.uint8)
    return np.ascontiguousarray(np.repeat(vig[..., None], 3, axis=2))  # [H,W,3] uint8


def expose(img: np.ndarray, vignette: np.ndarray, exposure: float) -> np.ndarray:
    """``img`` RGB uint8 [H,W,3] times the ``vignette`` gain (:func:`vignette_gain`) and the ``exposure`` gain."""
    return cv2.multiply(img, vignette, scale=exposure / 255.0)


def finish(img: np.ndarray, vignette: np.ndarray, cond, lut) -> np.ndarray:
    """The last stage of a camera image: the scene's own effects of ``cond`` for the camera of ``lut``
    (:class:`~bevbench.render.rig.CameraLUT`), then vignette and exposure (:func:`expose`).

    Forced night (``cond.night_gain`` < 1) darkens the ambient-lit image and adds the headlight beams
    (:mod:`bevbench.render.night`); forced rain (``cond.rain`` > 0) adds the streaks (:mod:`bevbench.render.rain`).
    Without them (every unforced frame) the image goes straight to :func:`expose`, as it always did."""
    if getattr(cond, "night_gain", 1.0) < 1.0:
        from bevbench.render.conditions import Light
        from bevbench.render.night import apply_night

        img = apply_night(img, lut.cam, lut.range_m, cond.night_gain, cond.headlights, Light.of(cond).top)
    if getattr(cond, "rain", 0.0) > 0.0:
        from bevbench.render.rain import add_rain

        img = add_rain(img, cond.rain, cond.wind, cond.frame_seed, lut.cam.name)
    return expose(img, vignette, cond.exposure)
