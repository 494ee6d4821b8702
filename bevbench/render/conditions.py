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

Forced weather (scene shifts, ``generate.force_weather``)
---------------------------------------------------------
``conditions_for(..., force=[...])`` applies CARLA ``WeatherParameters`` assignments (``"key=value"``, keys of
:data:`FORCE_KEYS`, checked by :func:`parse_force_weather`) to every frame, after the route's draw and drift:
the keys given replace those quantities, the others keep the route's values. Unlike a route's ``<weather>``
block they reach beyond the study's range:

* ``sun_altitude_angle`` below the horizon is kept (no clip at 8 degrees): the sun no longer lights anything
  (ambient light only), the final image gain falls with the altitude (``Conditions.night_gain`` =
  :func:`daylight`: 1 at +8 degrees down to :data:`NIGHT_GAIN` at -12 and below, applied in post-processing
  on the full image so that the dark scene keeps its detail) and the ego's headlights light the ground ahead
  (``Conditions.headlights``; both drawn by :mod:`bevbench.render.night`);
* ``fog_density`` d maps to a haze extinction of ``0.0025 * 60 ** (d / 100)`` per metre (d = 80: 0.066 per
  metre, 95 % haze at 45 m; d = 100: 0.15, 20 m) and greys the sky (cloudiness at least min(1, 1.2 d / 100) unless
  ``cloudiness`` is forced too); ``fog_distance`` and ``fog_falloff`` are accepted but the renderer's haze
  starts at the camera;
* ``precipitation`` p darkens the scene (brightness x (1 - 0.35 p / 100)), adds a little haze and rain streaks
  (``Conditions.rain``, drawn by :mod:`bevbench.render.rain`, seeded per frame by ``Conditions.frame_seed``;
  ``wind_intensity`` slants them); ``wetness`` / ``precipitation_deposits`` set the wet road as for a route.

The remaining CARLA keys (scattering, dust) are accepted and have no effect. Without ``force`` nothing of this
runs: the conditions, and so the images, are exactly those of the seeded draw.
"""
from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass

import numpy as np

from bevbench.errors import BevbenchError
from bevbench.render.materials import stable_seed

SUN_AZIMUTH_RATE = 0.25  # degrees per second of driving (CARLA's dynamic weather at speed factor 1)
DRIFT_PERIODS_S = ((40.0, 90.0), (90.0, 200.0), (200.0, 500.0))  # log-uniform ranges of the three terms' periods
DRIFT_TIME_SCALE = {"sun_elevation": 4.0, "cloudiness": 1.0, "fog": 1.0, "wetness": 2.0}  # periods x this
DRIFT_AMPLITUDE = {"sun_elevation": 25.0, "cloudiness": 0.5, "fog": 0.8, "wetness": 0.4}  # fog: in log fog
CLOUD_STEP = 0.02  # drifting cloudiness moves in steps of this from the route's base
FOG_STEP = 0.02  # drifting fog moves in steps of this in log fog (2 %) from the route's base
FOG_RANGE = (0.0015, 0.045)  # per metre, bounds of drifting fog
#: CARLA WeatherParameters keys ``generate.force_weather`` accepts, with their (min, max) ranges
FORCE_KEYS = {
    "cloudiness": (0.0, 100.0), "precipitation": (0.0, 100.0), "precipitation_deposits": (0.0, 100.0),
    "wind_intensity": (0.0, 100.0), "sun_azimuth_angle": (-360.0, 360.0), "sun_altitude_angle": (-90.0, 90.0),
    "fog_density": (0.0, 100.0), "fog_distance": (0.0, math.inf), "fog_falloff": (0.0, math.inf),
    "wetness": (0.0, 100.0), "scattering_intensity": (0.0, math.inf), "mie_scattering_scale": (0.0, math.inf),
    "rayleigh_scattering_scale": (0.0, math.inf), "dust_storm": (0.0, 100.0),
}
NIGHT_GAIN = 0.1  # image gain under a sun 12 degrees or more below the horizon (moon and sky glow)
FORCE_FIELD = "generate.force_weather"
#: the robustness benchmark's rendered scene shifts: ``generate.force_weather`` of each (docs/robustness.md)
SCENE_SHIFTS = {
    "night": ("sun_altitude_angle=-30", "cloudiness=10"),
    "heavy-fog": ("fog_density=80", "fog_distance=5"),
    "rain": ("precipitation=90", "precipitation_deposits=80", "wetness=90", "cloudiness=90"),
}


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
    night_gain: float = 1.0  # gain of the ambient-lit image in post-processing (forced night only: < 1)
    headlights: float = 0.0  # ego headlight intensity in [0, 1] (forced night only)
    rain: float = 0.0  # precipitation in [0, 1]: rain streaks (forced rain only)
    wind: float = 0.0  # wind in [0, 1]: slant of the rain streaks
    frame_seed: int = 0  # seed of the frame's random draws in post-processing (rain streaks)

    def to_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}


def conditions_for(
    seed: int, town: str, route_id: int, frame: int, *, vary: bool = True, route_weather: dict[str, float] | None = None,
    t_s: float | None = None, drift: bool = True, force: list[str] | tuple[str, ...] | None = None,
) -> Conditions:
    """Deterministic :class:`Conditions` for one frame from ``(seed, town, route, frame)`` and its driving time.

    Without ``vary`` every frame gets the nominal :class:`Conditions` (with ``force`` applied, if given). With it, a route's base conditions come
    from its CARLA ``<weather>`` block (``route_weather``: ``sun_azimuth_angle``, ``sun_altitude_angle``,
    ``cloudiness``, ``fog_density``, ``wetness``, ``precipitation_deposits`` on CARLA's scales) where given and
    are drawn from the seed otherwise; the brightness is drawn per route and the exposure jitters per frame.
    With ``t_s`` (seconds since the route's start) and ``drift`` (``generate.weather_drift``) the sun and the
    weather then drift smoothly along the route (module docstring: :func:`drift_conditions`); ``t_s=None`` or
    ``drift=False`` gives the route's base conditions for every frame. ``force`` (``generate.force_weather``,
    CARLA assignments ``"key=value"``) then overrides the weather it names (module docstring: forced weather);
    a bad assignment is a :class:`BevbenchError` naming ``generate.force_weather``.
    """
    if not vary:
        if not force:
            return Conditions()
        nominal = {k: v for k, v in Conditions().to_dict().items() if k in _WEATHER_FIELDS}
        return Conditions(**forced_conditions(nominal, parse_force_weather(force)), frame_seed=_frame_seed(seed, town, route_id, frame))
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
    exposure = float(f.uniform(0.94, 1.06))
    if force:
        cond = forced_conditions(cond, parse_force_weather(force))
        cond["frame_seed"] = _frame_seed(seed, town, route_id, frame)
    return Conditions(exposure=exposure, **cond)


_WEATHER_FIELDS = ("sun_azimuth", "sun_elevation", "brightness", "cloudiness", "fog", "wetness")


def _frame_seed(seed: int, town: str, route_id: int, frame: int) -> int:
    """The seed of a forced frame's post-processing draws (rain streaks), from (seed, town, route, frame)."""
    r = np.random.default_rng([stable_seed("frame-post", town), int(seed) & 0xFFFFFFFF, int(route_id), int(frame)])
    return int(r.integers(0, 2**31 - 1))


def parse_force_weather(assignments) -> dict[str, float]:
    """``generate.force_weather`` (a list of strings, or one string) -> ``{CARLA key: value}``. Each item is
    ``"key=value"`` (an item may hold several, comma-separated); a key outside :data:`FORCE_KEYS`, a repeated
    key, a value that is not a finite number or lies outside the key's range is a :class:`BevbenchError`
    naming ``generate.force_weather``."""
    if isinstance(assignments, str):
        assignments = [assignments]
    try:
        return dict(_parse_force(tuple(assignments)))
    except TypeError:  # an unhashable item: let the parser name it
        return dict(_parse_force.__wrapped__(list(assignments)))


@functools.lru_cache(maxsize=64)
def _parse_force(assignments) -> dict[str, float]:
    out: dict[str, float] = {}
    for item in assignments:
        if not isinstance(item, str):
            raise BevbenchError(f"expected 'key=value' strings, got {item!r}", field=FORCE_FIELD)
        for part in (p.strip() for p in item.split(",")):
            if not part:
                continue
            key, eq, text = (x.strip() for x in part.partition("="))
            if not eq:
                raise BevbenchError(f"{part!r} is not a 'key=value' assignment (e.g. sun_altitude_angle=-30)", field=FORCE_FIELD)
            if key not in FORCE_KEYS:
                raise BevbenchError(f"unknown CARLA weather parameter {key!r}; valid: {', '.join(sorted(FORCE_KEYS))}", field=FORCE_FIELD)
            if key in out:
                raise BevbenchError(f"{key} is assigned twice", field=FORCE_FIELD)
            try:
                value = float(text)
            except ValueError:
                raise BevbenchError(f"{key}={text!r} is not a number", field=FORCE_FIELD) from None
            lo, hi = FORCE_KEYS[key]
            if not math.isfinite(value) or not lo <= value <= hi:
                raise BevbenchError(f"{key}={text} is outside [{lo:g}, {hi:g}]", field=FORCE_FIELD)
            out[key] = value
    return out


def daylight(sun_altitude: float) -> float:
    """Image gain under a sun at ``sun_altitude`` degrees: 1 from +8 degrees up, falling linearly to
    :data:`NIGHT_GAIN` at -12 degrees (the end of nautical twilight) and below."""
    u = float(np.clip((sun_altitude + 12.0) / 20.0, 0.0, 1.0))
    return NIGHT_GAIN + (1.0 - NIGHT_GAIN) * u


def forced_conditions(cond: dict[str, float], w: dict[str, float]) -> dict[str, float]:
    """A frame's :class:`Conditions` field dict (without the exposure) with the forced CARLA weather ``w``
    (:func:`parse_force_weather`) applied (module docstring: forced weather)."""
    out = dict(cond)
    if "sun_azimuth_angle" in w:
        out["sun_azimuth"] = w["sun_azimuth_angle"] % 360.0
    if "cloudiness" in w:
        out["cloudiness"] = w["cloudiness"] / 100.0
    if "fog_density" in w:
        d = w["fog_density"] / 100.0
        out["fog"] = 0.0025 * 60.0**d
        if "cloudiness" not in w:
            out["cloudiness"] = max(out["cloudiness"], min(1.0, 1.2 * d))
    if "wetness" in w or "precipitation_deposits" in w:
        out["wetness"] = max(w.get("wetness", 0.0), w.get("precipitation_deposits", 0.0)) / 100.0
    if "sun_altitude_angle" in w:
        alt = w["sun_altitude_angle"]
        out["sun_elevation"] = alt
        out["night_gain"] = daylight(alt)
        out["headlights"] = float(np.clip((8.0 - alt) / 14.0, 0.0, 1.0))  # on from +8, full from -6 degrees
    rain = w.get("precipitation", 0.0) / 100.0
    if rain > 0:
        out["rain"] = rain
        out["brightness"] = out["brightness"] * (1.0 - 0.35 * rain)
        out["fog"] = max(out["fog"], 0.004 + 0.01 * rain)
    out["wind"] = w.get("wind_intensity", 0.0) / 100.0
    return out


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
