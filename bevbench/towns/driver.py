"""The driven ego: a kinematic vehicle following a dense route, perturbed by the study's expert noisers.

The study's collector (gustavokcouto/bev_transformer on Roach's ``carla_gym``) drives a constant-speed agent
at 6 m/s along the route, perturbed by two "expert noisers" (the recovery-data noise of CIL / LBC): a
longitudinal ``Throttle`` noiser (frequency 15, intensity 10, min 2.0 s) and a lateral ``Spike`` steering
noiser (frequency 25, intensity 4, min 0.5 s); the agent then recovers to the lane. The simulator ticks at
``fixed_delta_seconds = 0.1``. This module implements that behaviour from its description (no code taken):

* **Vehicle** -- kinematic bicycle about the rear axle (wheelbase ``L``): ``x' = v cos(psi)``,
  ``y' = v sin(psi)``, ``psi' = v tan(delta) / L`` in CARLA's world frame (left-handed, yaw in degrees from +x
  towards +y); the front-wheel angle ``delta = max_steer * steer`` follows the command with a first-order lag
  (``steer_tau_s``); the speed follows ``throttle`` (``accel_mps2`` per unit, ``brake_mps2`` per unit below
  zero). The ego pose reported is the vehicle centre (``L / 2`` ahead of the rear axle), as CARLA's actor
  location.
* **Agent** -- pure pursuit on the dense route: the target is the route point ``lookahead`` metres past the
  rear axle's projection, ``steer = atan(2 L sin(alpha) / lookahead) / max_steer``; a P speed controller
  (``speed_kp``) tracks the target speed, 6 m/s, lowered ahead of curves to ``sqrt(lat_accel / kappa)`` (the
  largest curvature within ``curve_preview_m``), never below ``min_speed_mps``.
* **Noisers** (:class:`ExpertNoiser`) -- *frequency* is noise events per minute (a Poisson process while the
  noiser is idle); an event has a random sign and an intensity jittered by +-2; its offset on the control
  (steer or throttle) ramps up linearly at ``0.03 x intensity`` per second, capped at 0.55, for ``min time +
  U(0.5, 2.0)`` s, then ramps back to zero at the same rate. Offsets are added to the agent's steer and
  throttle (then clipped to [-1, 1]).

:func:`drive_route` integrates at ``tick_s / substeps`` and records every tick; :class:`Drive` interpolates
the recorded states at any time (the generator places a route's frames uniformly in driving time, so frame
spacing follows speed). Everything is a pure function of the route and the seed.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from bevbench.errors import BevbenchError
from bevbench.towns.town import Route


# ----------------------------------------------------------------------------------------------- noise
@dataclass(frozen=True)
class NoiserSpec:
    """One expert noiser: events per minute, nominal intensity, minimum event time (s)."""

    frequency: float
    intensity: float
    min_s: float
    rate_per_intensity: float = 0.03  # offset ramp per second per unit intensity
    cap: float = 0.55  # largest offset
    extra_s: tuple[float, float] = (0.5, 2.0)  # event time = min_s + U(extra_s)
    jitter: float = 2.0  # intensity +- jitter per event


#: The study's noisers (Roach collector config): longitudinal throttle noise and lateral steering spikes.
STUDY_THROTTLE = NoiserSpec(frequency=15.0, intensity=10.0, min_s=2.0)
STUDY_STEER = NoiserSpec(frequency=25.0, intensity=4.0, min_s=0.5)


class ExpertNoiser:
    """Seeded state machine idle -> ramp up -> ramp down -> idle (module docstring). ``step(dt)`` gives the
    offset on the control at the end of the step."""

    def __init__(self, spec: NoiserSpec, rng: np.random.Generator):
        self.spec = spec
        self.rng = rng
        self.state = "idle"
        self.offset = 0.0
        self._rate = 0.0  # signed ramp rate (per second)
        self._left = 0.0  # seconds left in the ramp-up phase
        self._wait = self._gap()

    def _gap(self) -> float:
        return float(self.rng.exponential(60.0 / self.spec.frequency)) if self.spec.frequency > 0 else math.inf

    def step(self, dt: float) -> float:
        sp = self.spec
        if self.state == "idle":
            self._wait -= dt
            if self._wait <= 0.0:
                sign = 1.0 if self.rng.random() < 0.5 else -1.0
                intensity = max(0.0, sp.intensity + float(self.rng.uniform(-sp.jitter, sp.jitter)))
                self._rate = sign * sp.rate_per_intensity * intensity
                self._left = sp.min_s + float(self.rng.uniform(*sp.extra_s))
                self.state = "up"
        elif self.state == "up":
            self.offset = float(np.clip(self.offset + self._rate * dt, -sp.cap, sp.cap))
            self._left -= dt
            if self._left <= 0.0:
                self.state = "down"
        elif self.state == "down":
            step = abs(self._rate) * dt
            self.offset = 0.0 if abs(self.offset) <= step else self.offset - math.copysign(step, self.offset)
            if self.offset == 0.0:
                self.state = "idle"
                self._wait = self._gap()
        return self.offset

    def to_state(self) -> dict:
        """Everything a resumed run needs to continue bit for bit (JSON-able): the spec, the phase (``state``),
        the offset, the signed ramp rate, the ramp-up and idle times left (an infinite wait as None) and the
        generator's ``bit_generator.state``."""
        return {
            "spec": {**asdict(self.spec), "extra_s": list(self.spec.extra_s)},
            "state": self.state,
            "offset": float(self.offset),
            "rate": float(self._rate),
            "left": float(self._left),
            "wait": None if math.isinf(self._wait) else float(self._wait),
            "rng": self.rng.bit_generator.state,
        }

    @classmethod
    def from_state(cls, data: dict) -> "ExpertNoiser":
        """The noiser :meth:`to_state` saved (after a JSON round trip too)."""
        spec = NoiserSpec(**{**data["spec"], "extra_s": tuple(data["spec"]["extra_s"])})
        rng_state = data["rng"]
        bit_gen = getattr(np.random, rng_state["bit_generator"])()
        bit_gen.state = rng_state
        self = cls.__new__(cls)
        self.spec, self.rng = spec, np.random.Generator(bit_gen)
        self.state, self.offset = str(data["state"]), float(data["offset"])
        self._rate, self._left = float(data["rate"]), float(data["left"])
        self._wait = math.inf if data["wait"] is None else float(data["wait"])
        return self


def study_noisers(seed_seq: list[int] | int, params) -> tuple[ExpertNoiser | None, ExpertNoiser | None]:
    """(steering noiser, throttle noiser) of ``params.steer`` / ``params.throttle`` (None where that spec is
    None), seeded from ``seed_seq`` (e.g. :func:`bevbench.data.frames.drive_seed`): a parent generator draws
    one seed for the steering noiser, then one for the throttle noiser. :func:`drive_route` and the recorder's
    drive mode use it, so both get the same noise for the same seed."""
    rng = np.random.default_rng(seed_seq)
    steer = ExpertNoiser(params.steer, np.random.default_rng(rng.integers(1 << 62))) if params.steer else None
    throttle = ExpertNoiser(params.throttle, np.random.default_rng(rng.integers(1 << 62))) if params.throttle else None
    return steer, throttle


# ----------------------------------------------------------------------------------------------- driver
@dataclass(frozen=True)
class DriverParams:
    """Vehicle, agent and noise parameters (the study's values by default; see :class:`bevbench.config.DriveConfig`)."""

    speed_mps: float = 6.0
    min_speed_mps: float = 2.5
    lat_accel_mps2: float = 1.5  # curve speed limit sqrt(lat_accel / kappa)
    curve_preview_m: float = 12.0
    wheelbase_m: float = 2.9
    max_steer_deg: float = 70.0  # front-wheel angle at steer = 1
    steer_tau_s: float = 0.15
    lookahead_m: float = 2.5  # pure pursuit: lookahead = max(lookahead_m, lookahead_s * v)
    lookahead_s: float = 0.45
    speed_kp: float = 0.5  # throttle per m/s of speed error
    accel_mps2: float = 3.0
    brake_mps2: float = 6.0
    throttle: NoiserSpec | None = STUDY_THROTTLE
    steer: NoiserSpec | None = STUDY_STEER
    tick_s: float = 0.1
    substeps: int = 2

    @classmethod
    def from_config(cls, drive, tick_s: float = 0.1) -> "DriverParams":
        """From a :class:`bevbench.config.DriveConfig` (``noise=False`` drops both noisers)."""
        return cls(speed_mps=drive.speed_mps, min_speed_mps=drive.min_speed_mps, lat_accel_mps2=drive.lat_accel_mps2,
                   wheelbase_m=drive.wheelbase_m, max_steer_deg=drive.max_steer_deg, lookahead_m=drive.lookahead_m,
                   lookahead_s=drive.lookahead_s, throttle=STUDY_THROTTLE if drive.noise else None,
                   steer=STUDY_STEER if drive.noise else None, tick_s=float(tick_s))


#: Per recorded tick: time, ego centre pose, route progress, errors against the route, speed, controls.
STATE_FIELDS = ("t", "x", "y", "yaw", "s", "offset", "heading_err", "speed", "steer", "steer_noise", "throttle_noise")


@dataclass
class Drive:
    """A driven route: ``states`` [T, len(STATE_FIELDS)] recorded every ``tick_s`` (``yaw`` and
    ``heading_err`` in degrees, yaw unwrapped; ``offset`` metres, positive to the right of the route)."""

    route: Route
    states: np.ndarray
    tick_s: float

    def col(self, name: str) -> np.ndarray:
        return self.states[:, STATE_FIELDS.index(name)]

    @property
    def duration_s(self) -> float:
        return float(self.states[-1, 0])

    def at(self, t: np.ndarray | float) -> dict[str, np.ndarray]:
        """Every state field linearly interpolated at times ``t`` (seconds; clipped to the drive)."""
        tt = np.clip(np.asarray(t, np.float64), 0.0, self.duration_s)
        ts = self.col("t")
        return {f: np.interp(tt, ts, self.states[:, i]) for i, f in enumerate(STATE_FIELDS)}

    def frame_times(self, n: int) -> np.ndarray:
        """Times of ``n`` frames spread uniformly over the drive: ``(k + 0.5) * T / n``, [n]."""
        return (np.arange(n, dtype=np.float64) + 0.5) * (self.duration_s / max(n, 1))


class _RouteTrack:
    """Projection of points on the dense route with a moving search window (progress is local)."""

    def __init__(self, route: Route):
        self.xy = np.asarray(route.xy, np.float64)  # [N,2]
        self.s = np.asarray(route.s, np.float64)  # [N]
        d = np.diff(self.xy, axis=0)
        self.seg_len = np.maximum(np.linalg.norm(d, axis=1), 1e-9)  # [N-1]
        self.seg_dir = d / self.seg_len[:, None]  # [N-1,2]
        self.yaw_u = np.unwrap(np.radians(route.yaw))  # [N] radians, unwrapped
        self.length = float(self.s[-1])

    def project(self, p: np.ndarray, s_hint: float, back_m: float = 4.0, ahead_m: float = 12.0) -> tuple[float, float, float]:
        """(s, signed lateral offset (right +), route heading rad) of point ``p`` near ``s_hint``."""
        lo = max(0, int(np.searchsorted(self.s, s_hint - back_m)) - 1)
        hi = min(len(self.seg_len), int(np.searchsorted(self.s, s_hint + ahead_m)) + 1)
        a = self.xy[lo:hi]  # [M,2] segment starts
        u = self.seg_dir[lo:hi]  # [M,2]
        rel = p[None, :] - a
        along = np.clip(np.einsum("ij,ij->i", rel, u), 0.0, self.seg_len[lo:hi])
        foot = a + u * along[:, None]
        dist = np.linalg.norm(p[None, :] - foot, axis=1)
        j = int(np.argmin(dist))
        i = lo + j
        s = float(self.s[i] + along[j])
        r = p - foot[j]
        side = u[j, 0] * r[1] - u[j, 1] * r[0]  # z of (u x r): > 0 when r is to the right in CARLA's left-handed frame
        off = float(math.copysign(dist[j], side)) if dist[j] > 0 else 0.0
        w = along[j] / self.seg_len[i]
        heading = float(self.yaw_u[i] * (1 - w) + self.yaw_u[i + 1] * w)
        return s, off, heading

    def point(self, s: float) -> np.ndarray:
        s = min(max(s, 0.0), self.length)
        return np.array([np.interp(s, self.s, self.xy[:, 0]), np.interp(s, self.s, self.xy[:, 1])])


def curvature(route: Route, window_m: float = 4.0) -> np.ndarray:
    """|heading change| per metre over a centred window, [N] (1/m)."""
    yaw = np.unwrap(np.radians(route.yaw))
    s = np.asarray(route.s, np.float64)
    h = window_m / 2
    a = np.interp(s - h, s, yaw)
    b = np.interp(s + h, s, yaw)
    span = np.clip(s + h, 0, s[-1]) - np.clip(s - h, 0, s[-1])
    return np.abs(b - a) / np.maximum(span, 1e-6)


def drive_route(route: Route, params: DriverParams, seed_seq: list[int] | int, *, max_time_s: float | None = None) -> Drive:
    """Drive ``route`` from rest at its start to its end (module docstring). ``seed_seq`` seeds the noisers."""
    p = params
    if len(route.s) < 2 or route.length_m <= 1.0:
        raise BevbenchError("route too short to drive", field=f"{route.town} route {route.route_id}")
    steer_noise, throttle_noise = study_noisers(seed_seq, p)
    track = _RouteTrack(route)
    kappa = curvature(route)
    s_grid = track.s
    # speed limit along the route: the largest curvature within the preview ahead
    preview = max(1, int(round(p.curve_preview_m / max(float(np.median(np.diff(s_grid))), 1e-3))))
    k_ahead = np.array([kappa[i : i + preview + 1].max() for i in range(len(kappa))])
    v_limit = np.clip(np.sqrt(p.lat_accel_mps2 / np.maximum(k_ahead, 1e-6)), p.min_speed_mps, p.speed_mps)

    L = float(p.wheelbase_m)
    max_steer = math.radians(p.max_steer_deg)
    dt = float(p.tick_s) / int(p.substeps)
    # start: vehicle centre on the route start, along the route, at rest
    psi = float(track.yaw_u[0])
    c0 = track.point(0.0)
    rear = c0 - (L / 2) * np.array([math.cos(psi), math.sin(psi)])
    v, delta, s_rear, s_c = 0.0, 0.0, 0.0, 0.0
    t = 0.0
    limit = max_time_s if max_time_s is not None else 10.0 * route.length_m / max(p.min_speed_mps, 0.1) + 60.0
    rows: list[tuple[float, ...]] = []
    n_sub = 0
    sn = tn = 0.0
    steer_cmd = 0.0

    def record() -> None:
        centre = rear + (L / 2) * np.array([math.cos(psi), math.sin(psi)])
        s_c_, off, head = track.project(centre, s_c)
        err = math.degrees(psi - head)
        rows.append((t, float(centre[0]), float(centre[1]), math.degrees(psi), s_c_, off, (err + 180.0) % 360.0 - 180.0, v, steer_cmd, sn, tn))

    record()
    while True:
        # agent: pure pursuit about the rear axle, P speed control
        s_rear, _, _ = track.project(rear, s_rear)
        ld = max(p.lookahead_m, p.lookahead_s * v)
        target = track.point(s_rear + ld)
        vec = target - rear
        alpha = math.atan2(vec[1], vec[0]) - psi
        alpha = (alpha + math.pi) % (2 * math.pi) - math.pi
        pp = math.atan2(2.0 * L * math.sin(alpha), ld) / max_steer
        v_t = float(np.interp(s_rear + L / 2, s_grid, v_limit))
        thr = p.speed_kp * (v_t - v)
        sn = steer_noise.step(dt) if steer_noise else 0.0
        tn = throttle_noise.step(dt) if throttle_noise else 0.0
        steer_cmd = float(np.clip(pp + sn, -1.0, 1.0))
        throttle = float(np.clip(thr + tn, -1.0, 1.0))
        # vehicle
        delta += (steer_cmd * max_steer - delta) * min(1.0, dt / max(p.steer_tau_s, 1e-6))
        acc = throttle * (p.accel_mps2 if throttle >= 0 else p.brake_mps2)
        v = max(0.0, v + acc * dt)
        psi += v * math.tan(delta) / L * dt
        rear = rear + v * dt * np.array([math.cos(psi), math.sin(psi)])
        t += dt
        n_sub += 1
        if n_sub % int(p.substeps) == 0:
            s_c = rows[-1][4]
            record()
            if rows[-1][4] >= track.length - 0.25:
                break
        if t > limit:
            raise BevbenchError(f"the driver did not reach the route end within {limit:.0f} s (stuck at s={rows[-1][4]:.1f} m)",
                                field=f"{route.town} route {route.route_id}")
    states = np.asarray(rows, np.float64)
    states[:, STATE_FIELDS.index("yaw")] = np.degrees(np.unwrap(np.radians(states[:, STATE_FIELDS.index("yaw")])))
    return Drive(route=route, states=states, tick_s=float(p.tick_s))


def drive_stats(offsets: np.ndarray, heading_errs: np.ndarray, *, moved_m: float = 0.1) -> dict[str, float]:
    """Lateral offset (m) and heading error (deg) statistics of frames: mean |.|, p95 |.|, max |.|, and the share
    of frames further than ``moved_m`` from the lane centre."""
    o = np.abs(np.asarray(offsets, np.float64))
    h = np.abs(np.asarray(heading_errs, np.float64))
    if len(o) == 0:
        return {}
    return {"frames": int(len(o)), "offset_mean_m": round(float(o.mean()), 4), "offset_p95_m": round(float(np.percentile(o, 95)), 4),
            "offset_max_m": round(float(o.max()), 4), "heading_err_mean_deg": round(float(h.mean()), 3),
            "heading_err_p95_deg": round(float(np.percentile(h, 95)), 3), "heading_err_max_deg": round(float(h.max()), 3),
            "off_centre_share": round(float((o > moved_m).mean()), 4)}
