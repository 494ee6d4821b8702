"""Night in post-processing: the ambient-lit image darkened to the night level, and the ego's headlight cones
lighting the ground ahead (forced night, ``Conditions.night_gain`` < 1; see :mod:`bevbench.render.conditions`).

The scene is rendered as under an overcast sky with the sun below the horizon (ambient light only), then each
pixel is scaled by a per-camera gain map built once per (camera, conditions):

    gain = night_gain * MOONLIGHT + headlights * beam(ground point) * HEADLIGHT_RGB / ambient

``beam`` is the illuminance of two low-beam headlamps (:data:`LAMPS`, ego frame, CARLA axes) on the ground
point the pixel sees: a horizontal Gaussian cone of :data:`BEAM_HALF_WIDTH_DEG` around the heading, a
vertical profile that is brightest just below the horizontal (a low beam lights the road 10-40 m ahead and
cuts off above it) times the inverse-square law and the cosine of incidence, normalised to 1 on the ground
:data:`REFERENCE_M` ahead.
Dividing by the ambient term turns the ambient-lit pixel back into its albedo, so a lit road shows its
texture and markings at about daylight level while the sky and everything beyond the beams stay dark. The
rear camera sees no beam (the lamps point forward); objects take the gain of the ground point behind them
(they are drawn over the ground), a small error at the edges of the cones. The beam saturates softly
(``BEAM_CEILING * tanh(beam / BEAM_CEILING)``) so that the road just ahead of the car is bright, not white.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

LAMPS = ((2.3, -0.75, 0.7), (2.3, 0.75, 0.7))  # headlamp positions (x, y, z) in the ego frame, metres
BEAM_HALF_WIDTH_DEG = 16.0  # horizontal sigma of each lamp's cone about the heading
BEAM_PEAK_DEG = 1.6  # depression below horizontal of the beam's hot spot (the road ~25 m ahead)
BEAM_SPREAD_DEG = (1.2, 8.0)  # vertical sigma above (sharp cut-off) and below the hot spot
HEADLIGHT_GAIN = 0.75 # ground illuminance at the beam's peak relative to the daylight the albedo was shaded for
HEADLIGHT_RGB = np.array([1.0, 0.96, 0.86], np.float32)  # halogen white
MOONLIGHT = np.array([0.78, 0.88, 1.12], np.float32)  # bluish tint of the night level (scotopic look)

REFERENCE_M = 15.0  # the beam is normalised to 1 on the ground this far ahead of the lamps, on axis
BEAM_CEILING = 1.2  # the beam saturates softly (tanh) towards this: the near road is bright, not blown out

_BEAMS: dict[tuple, np.ndarray] = {}


def _on_axis(rho: float) -> float:
    """One lamp's ground illuminance (unnormalised) ``rho`` metres straight ahead of it."""
    lz = LAMPS[0][2]
    up, down = BEAM_SPREAD_DEG
    off = math.degrees(math.atan2(lz, rho)) - BEAM_PEAK_DEG
    vert = math.exp(-0.5 * (off / (up if off < 0 else down)) ** 2)
    dist2 = rho**2 + lz**2
    return vert * (lz / math.sqrt(dist2)) / dist2


def beam_map(cam, range_m: np.ndarray) -> np.ndarray:
    """Headlight illuminance float32 [H,W] in [0, 1] on the ground point of each pixel of ``cam`` (a
    :class:`~bevbench.render.rig.Camera`; ``range_m`` [H,W] its ray length to the ground, huge for the sky),
    0 where the pixel sees no ground. Cached per camera."""
    key = (cam.name, cam.width, cam.height, tuple(np.round(np.asarray(cam.E), 6).reshape(-1)))
    hit = _BEAMS.get(key)
    if hit is not None:
        return hit
    d, c = cam.rays_ego()  # [H,W,3] unit rays, [3] camera centre (ego frame)
    ground = range_m < 1e6  # [H,W]
    t = np.where(ground, range_m, 0.0)
    gx, gy = c[0] + t * d[..., 0], c[1] + t * d[..., 1]  # [H,W] ego ground point, metres
    total = np.zeros(range_m.shape, np.float64)
    up, down = BEAM_SPREAD_DEG
    for lx, ly, lz in LAMPS:
        vx, vy = gx - lx, gy - ly  # [H,W] lamp -> ground point
        rho = np.hypot(vx, vy)
        dist2 = rho**2 + lz**2
        az = np.degrees(np.arctan2(vy, vx))  # [H,W] degrees off the heading
        dep = np.degrees(np.arctan2(lz, rho))  # [H,W] depression below horizontal
        off = dep - BEAM_PEAK_DEG
        vert = np.exp(-0.5 * (off / np.where(off < 0, up, down)) ** 2)
        cone = np.exp(-0.5 * (az / BEAM_HALF_WIDTH_DEG) ** 2) * vert * (vx > 0)
        total += cone * (lz / np.sqrt(dist2)) / dist2  # intensity x cos(incidence) / distance^2
    total = np.where(ground, total, 0.0)
    rel = total / (2.0 * _on_axis(REFERENCE_M))  # [H,W], 1 at REFERENCE_M ahead
    out = (BEAM_CEILING * np.tanh(rel / BEAM_CEILING)).astype(np.float32)  # [H,W] soft-saturated near the car
    _BEAMS[key] = out
    return out


def night_gain_map(cam, range_m: np.ndarray, night_gain: float, headlights: float, ambient: float) -> np.ndarray:
    """Per-pixel RGB gain float32 [H,W,3] of a night frame (module docstring); ``ambient`` is the light gain
    of the ground the image was shaded with (``Light.top``)."""
    base = np.broadcast_to(np.float32(night_gain) * MOONLIGHT, (*range_m.shape, 3))  # [H,W,3]
    if headlights <= 0:
        return np.ascontiguousarray(base)
    beam = beam_map(cam, range_m) * np.float32(headlights * HEADLIGHT_GAIN / max(ambient, 1e-3))  # [H,W]
    return base + beam[..., None] * HEADLIGHT_RGB  # [H,W,3]


def apply_night(img: np.ndarray, cam, range_m: np.ndarray, night_gain: float, headlights: float, ambient: float) -> np.ndarray:
    """``img`` RGB uint8 [H,W,3] (ambient-lit) at night: times :func:`night_gain_map`, saturated to uint8."""
    gain = night_gain_map(cam, range_m, night_gain, headlights, ambient)  # [H,W,3]
    return cv2.multiply(img.astype(np.float32), gain, dtype=cv2.CV_32F).clip(0, 255).astype(np.uint8)  # [H,W,3]
