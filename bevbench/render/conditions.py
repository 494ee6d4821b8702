"""Lighting and weather of a frame: :class:`Conditions`, drawn per route and drifting along it by
:func:`conditions_for`, and the :class:`Light` (sun direction, ambient and diffuse terms) that the ground and
object stages shade with.

Weather drift (the study's dynamic weather)
-------------------------------------------
The study recorded with CARLA's dynamic weather (Roach's ``dynamic_1.0`` weather group): the sun and the
weather change while the car drives. With ``t_s`` (seconds since the route's start) :func:`conditions_for`
moves a route's base conditions smoothly along it, as a pure function of (seed, town, route, t_s):

* the sun azimuth turns at :data:`SUN_AZIMUTH_RATE` (0.25 degrees/s, CARLA's dynamic-weather rate);
* the sun elevation, cloudiness, fog and wetness follow seeded low-frequency curves: each a sum of three
  sinusoids with periods drawn log-uniformly from :data:`DRIFT_PERIODS_S` (times the quantity's
  :data:`DRIFT_TIME_SCALE`) and seeded phases, shifted to be 0 at the start and scaled to [-1, 1]; the fog
  curve is half the cloud curve (overcast is hazier) and half its own. The offsets are
  :data:`DRIFT_AMPLITUDE` times the curve: elevation +-25 degrees (within [8, 90]), cloudiness +-0.5 (within
  [0, 1]), fog times exp(+-0.8) (within [0.0015, 0.045] per metre), wetness +-0.4 on wet routes (within
  [min(base, 0.1), 1]; dry routes stay dry: the renderer draws no rain);
* brightness stays the route's, the exposure still jitters per frame.

At ``t_s = 0`` the drifted conditions equal the route's base ones; consecutive frames (0.1 to 1 s apart)
differ by a fraction of a degree and a percent, a 100-200 s route sees the sun move by 25-50 degrees and the
clouds and fog by tens of percent. Cloudiness and fog are quantised along the route (steps of
:data:`CLOUD_STEP` and of :data:`FOG_STEP` in log fog, counted from the route's base, far below what a frame
shows) so that the renderer's per-(fog, haze colour) ground haze weights are reused over runs of frames.
"""
from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass

import numpy as np

from bevbench.render.materials import stable_seed

SUN_AZIMUTH_RATE = 0.25  # degrees per second of driving (CARLA's dynamic weather at speed factor 1)
DRIFT_PERIODS_S = ((40.0, 90.0), (90.0, 200.0), (200.0, 500.0))  # log-uniform ranges of the three terms' periods
DRIFT_TIME_SCALE = {"sun_elevation": 4.0, "cloudiness": 1.0, "fog": 1.0, "wetness": 2.0}  # periods x this
DRIFT_AMPLITUDE = {"sun_elevation": 25.0, "cloudiness": 0.5, "fog": 0.8, "wetness": 0.4}  # fog: in log fog
CLOUD_STEP = 0.02  # drifting cloudiness moves in steps of this from the route's base
FOG_STEP = 0.02  # drifting fog moves in steps of this in log fog (2 %) from the route's base
FOG_RANGE = (0.0015, 0.045)  # per metre, bounds of drifting fog


@dataclass(frozen=True)
class Conditions:
    """Lighting and weather of one frame.

    ``sun_azimuth`` is measured in the world x-y plane like a CARLA yaw (degrees from +x towards +y),
    ``sun_elevation`` above the horizon (degrees). ``brightness`` and ``exposure`` are gains (1 = nominal),
    ``cloudiness`` and ``wetness`` are in [0, 1], ``fog`` is the haze extinction per metre.
    """

    sun_azimuth: float = 30.0
    sun_elevation: float = 50.0
    brightness: float = 1.0
    cloudiness: float = 0.2
    fog: float = 0.004
    wetness: float = 0.0
    exposure: float = 1.0

    def to_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}


def conditions_for(
    seed: int, town: str, route_id: int, frame: int, *, vary: bool = True, route_weather: dict[str, float] | None = None,
    t_s: float | None = None, drift: bool = True,
) -> Conditions:
    """Deterministic :class:`Conditions` for one frame from ``(seed, town, route, frame)`` and its driving time.

    Without ``vary`` every frame gets the nominal :class:`Conditions`. With it, a route's base conditions come
    from its CARLA ``<weather>`` block (``route_weather``: ``sun_azimuth_angle``, ``sun_altitude_angle``,
    ``cloudiness``, ``fog_density``, ``wetness``, ``precipitation_deposits`` on CARLA's scales) where given and
    are drawn from the seed otherwise; the brightness is drawn per route and the exposure jitters per frame.
    With ``t_s`` (seconds since the route's start) and ``drift`` (``generate.weather_drift``) the sun and the
    weather then drift smoothly along the route (module docstring: :func:`drift_conditions`); ``t_s=None`` or
    ``drift=False`` gives the route's base conditions for every frame.
    """
    if not vary:
        return Conditions()
    r = np.random.default_rng([stable_seed("route-weather", town), int(seed) & 0xFFFFFFFF, int(route_id)])
    cond = dict(
        sun_azimuth=float(r.uniform(0.0, 360.0)),
        sun_elevation=float(r.uniform(18.0, 72.0)),
        brightness=float(r.uniform(0.85, 1.12)),
        cloudiness=float(np.clip(r.beta(1.3, 2.2), 0.0, 1.0)),
        fog=float(r.uniform(0.0025, 0.011)),
        wetness=float(r.uniform(0.3, 0.85)) if r.random() < 0.3 else 0.0,
    )
    w = {k: float(v) for k, v in (route_weather or {}).items() if isinstance(v, (int, float)) and math.isfinite(float(v))}
    if "sun_azimuth_angle" in w:
        cond["sun_azimuth"] = w["sun_azimuth_angle"] % 360.0
    if "sun_altitude_angle" in w:
        cond["sun_elevation"] = float(np.clip(w["sun_altitude_angle"], 8.0, 90.0))
    if "cloudiness" in w:
        cond["cloudiness"] = float(np.clip(w["cloudiness"] / 100.0, 0.0, 1.0))
    if "fog_density" in w:
        cond["fog"] = 0.0025 + 0.0004 * float(np.clip(w["fog_density"], 0.0, 100.0))
    if "wetness" in w or "precipitation_deposits" in w:
        cond["wetness"] = float(np.clip(max(w.get("wetness", 0.0), w.get("precipitation_deposits", 0.0)) / 100.0, 0.0, 1.0))
    if drift and t_s is not None:
        cond = drift_conditions(cond, _drift_curves(int(seed), str(town), int(route_id)), float(t_s))
    f = np.random.default_rng([stable_seed("frame-exposure", town), int(seed) & 0xFFFFFFFF, int(route_id), int(frame)])
    return Conditions(exposure=float(f.uniform(0.94, 1.06)), **cond)


@functools.lru_cache(maxsize=512)
def _drift_curves(seed: int, town: str, route_id: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """A route's seeded drift curves: per quantity (:data:`DRIFT_AMPLITUDE`'s keys) the periods [3] (seconds)
    and phases [3] (radians) of its three sinusoids."""
    r = np.random.default_rng([stable_seed("weather-drift", town), seed & 0xFFFFFFFF, route_id])
    out = {}
    for name, scale in DRIFT_TIME_SCALE.items():
        lo, hi = np.log(np.array(DRIFT_PERIODS_S)).T
        periods = scale * np.exp(r.uniform(lo, hi))
        out[name] = (periods, r.uniform(0.0, 2.0 * np.pi, 3))
    return out


def drift_curve(t_s: float, periods: np.ndarray, phases: np.ndarray) -> float:
    """A smooth curve in [-1, 1] that is 0 at ``t_s = 0``: the mean over the terms of
    (sin(2 pi t / period + phase) - sin(phase)) / 2."""
    return float(np.mean(np.sin(2.0 * np.pi * t_s / periods + phases) - np.sin(phases))) / 2.0


def drift_conditions(base: dict[str, float], curves: dict[str, tuple[np.ndarray, np.ndarray]], t_s: float) -> dict[str, float]:
    """The route's ``base`` conditions (a :class:`Conditions` field dict without the exposure) drifted to
    ``t_s`` seconds along it by the route's ``curves`` (module docstring). Equal to ``base`` at ``t_s = 0``."""
    if not math.isfinite(t_s):
        raise ValueError(f"t_s must be finite, got {t_s!r}")
    u = {k: drift_curve(t_s, *pc) for k, pc in curves.items()}
    amp = DRIFT_AMPLITUDE
    out = dict(base)
    out["sun_azimuth"] = (base["sun_azimuth"] + SUN_AZIMUTH_RATE * t_s) % 360.0
    out["sun_elevation"] = float(np.clip(base["sun_elevation"] + amp["sun_elevation"] * u["sun_elevation"], 8.0, 90.0))
    cl = amp["cloudiness"] * u["cloudiness"]
    out["cloudiness"] = float(np.clip(base["cloudiness"] + CLOUD_STEP * round(cl / CLOUD_STEP), 0.0, 1.0))
    log_fog = amp["fog"] * 0.5 * (u["cloudiness"] + u["fog"])
    fog_lo, fog_hi = min(FOG_RANGE[0], base["fog"]), max(FOG_RANGE[1], base["fog"])
    out["fog"] = float(np.clip(base["fog"] * math.exp(FOG_STEP * round(log_fog / FOG_STEP)), fog_lo, fog_hi))
    if base["wetness"] > 0:
        lo = min(base["wetness"], 0.1)
        out["wetness"] = float(np.clip(base["wetness"] + amp["wetness"] * u["wetness"], lo, 1.0))
    return out


def sun_vector(cond: Conditions) -> np.ndarray:
    """Unit vector towards the sun [3] in the world frame."""
    a, e = math.radians(cond.sun_azimuth), math.radians(cond.sun_elevation)
    return np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])


@dataclass(frozen=True)
class Light:
    """How a frame's surfaces are lit: a lambertian sun plus an ambient term, both set by the cloudiness.

    A surface with unit normal n gets ``ambient + diffuse * max(0, n . sun)`` times ``cond.brightness``."""

    sun: np.ndarray  # [3] world, towards the sun
    ambient: float
    diffuse: float
    cond: Conditions

    @classmethod
    def of(cls, cond: Conditions) -> "Light":
        """The light of ``cond``: clouds dim the sun and raise the ambient term."""
        return cls(sun_vector(cond), 0.42 + 0.25 * cond.cloudiness, (1.0 - 0.75 * cond.cloudiness) * 0.75, cond)

    @property
    def top(self) -> float:
        """The gain of a horizontal surface facing up (the ground, roofs), brightness included."""
        return (self.ambient + self.diffuse * max(0.0, float(self.sun[2]))) * self.cond.brightness
