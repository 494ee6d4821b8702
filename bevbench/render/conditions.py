"""Lighting and weather of a frame: :class:`Conditions`, drawn per route and frame by :func:`conditions_for`,
and the :class:`Light` (sun direction, ambient and diffuse terms) that the ground and object stages shade with.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from bevbench.render.materials import stable_seed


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
    seed: int, town: str, route_id: int, frame: int, *, vary: bool = True, route_weather: dict[str, float] | None = None
) -> Conditions:
    """Deterministic :class:`Conditions` for one frame from ``(seed, town, route, frame)``.

    Without ``vary`` every frame gets the nominal :class:`Conditions`. With it, a route's base conditions come
    from its CARLA ``<weather>`` block (``route_weather``: ``sun_azimuth_angle``, ``sun_altitude_angle``,
    ``cloudiness``, ``fog_density``, ``wetness``, ``precipitation_deposits`` on CARLA's scales) where given and
    are drawn from the seed otherwise; the brightness is drawn per route and the exposure jitters per frame.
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
    f = np.random.default_rng([stable_seed("frame-exposure", town), int(seed) & 0xFFFFFFFF, int(route_id), int(frame)])
    return Conditions(exposure=float(f.uniform(0.94, 1.06)), **cond)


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
