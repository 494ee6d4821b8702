"""The study's driver noise on the recorder's drive mode (``record.noise``, docs/recording.md).

The generator's driven ego (:func:`bevbench.towns.driver.drive_route`) is perturbed by the study's two expert
noisers, a lateral ``Spike`` steering noiser and a longitudinal ``Throttle`` noiser
(:data:`~bevbench.towns.driver.STUDY_STEER`, :data:`~bevbench.towns.driver.STUDY_THROTTLE`). :class:`DriveNoise`
puts the same two noisers, seeded the same way (:func:`bevbench.data.frames.drive_seed` of
``generate.seed``, town and route id, through :func:`bevbench.towns.driver.study_noisers`), on the commands of
the recorder's :class:`~bevbench.record.follower.RouteFollower`: stepped once per server tick
(``record.fixed_delta_s``), the steering offset is added to the steer and the throttle offset to the
longitudinal command (positive: more throttle, negative: brake) before both are clipped, as ``drive_route``
does. At ``fixed_delta_s = 0.05`` (the default) the offsets are step for step those of the generator's
noisers for the same route and seed (the generator steps them every 0.05 s substep); the real vehicle's
response to them is CARLA's physics, not the generator's kinematic bicycle.

:meth:`DriveNoise.to_state` / :meth:`DriveNoise.from_state` carry both noisers (phase, offset, ramp, times
left and their generators' states) through the route's progress file, so a resumed route continues the same
noise.
"""
from __future__ import annotations

import json
from dataclasses import asdict

from bevbench.towns.driver import STUDY_STEER, STUDY_THROTTLE, DriverParams, ExpertNoiser, study_noisers


def noise_fingerprint(cfg) -> dict | bool:
    """What a partial route's noise depends on (``False`` when ``record.noise`` is off), JSON-normalised so
    that it compares equal to its saved copy."""
    if not cfg.record.noise:
        return False
    return json.loads(json.dumps({"seed": int(cfg.generate.seed), "steer": asdict(STUDY_STEER), "throttle": asdict(STUDY_THROTTLE)}))


class DriveNoise:
    """The study's steering and throttle noisers of one route (either may be None: no offset)."""

    def __init__(self, steer: ExpertNoiser | None, throttle: ExpertNoiser | None):
        self.steer = steer
        self.throttle = throttle

    @classmethod
    def for_route(cls, cfg, route) -> "DriveNoise | None":
        """The route's noise under ``cfg`` (None when ``record.noise`` is off)."""
        if not cfg.record.noise:
            return None
        from bevbench.data.frames import drive_seed

        return cls(*study_noisers(drive_seed(cfg.generate.seed, route.town, route.route_id), DriverParams()))

    def step(self, dt: float) -> tuple[float, float]:
        """Advance both noisers by one tick of ``dt`` seconds -> (steering offset, throttle offset)."""
        sn = self.steer.step(dt) if self.steer else 0.0
        tn = self.throttle.step(dt) if self.throttle else 0.0
        return sn, tn

    def to_state(self) -> dict:
        """JSON-able state of both noisers (:meth:`ExpertNoiser.to_state`)."""
        return {"steer": self.steer.to_state() if self.steer else None, "throttle": self.throttle.to_state() if self.throttle else None}

    @classmethod
    def from_state(cls, data: dict) -> "DriveNoise":
        """The noise :meth:`to_state` saved."""
        return cls(*(ExpertNoiser.from_state(data[k]) if data.get(k) else None for k in ("steer", "throttle")))
