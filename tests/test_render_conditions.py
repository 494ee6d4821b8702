"""Lighting and weather: the per-route draw is unchanged, and with ``t_s`` it drifts smoothly along the route."""
import math

import numpy as np
import pytest

from bevbench.config import default_rig
from bevbench.render.conditions import CLOUD_STEP, FOG_RANGE, FOG_STEP, SUN_AZIMUTH_RATE, Conditions, conditions_for
from bevbench.render.rig import build_rig
from bevbench.render.synthetic import synthetic_town

WEATHER = ("sun_azimuth", "sun_elevation", "brightness", "cloudiness", "fog", "wetness")
KEYS = [(seed, town, rid) for seed in (0, 1, 7) for town in ("Town01", "Town02") for rid in range(6)]


def _az_diff(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


def test_without_drift_the_conditions_are_the_route_draw_as_before():
    # the numbers of the per-route draw before the weather drift existed (pinned: the seed's datasets keep them)
    c = conditions_for(3, "Town01", 4, 17)
    assert c == Conditions(sun_azimuth=295.39640544834555, sun_elevation=54.036573298989076, brightness=1.0246585343151728,
                           cloudiness=0.3370791922261448, fog=0.0036898867307449713, wetness=0.0, exposure=0.9825885298908812)
    w = {"sun_altitude_angle": 70, "cloudiness": 50, "wetness": 40, "fog_density": 10}
    cw = conditions_for(0, "Town02", 2, 5, route_weather=w)
    assert (cw.sun_elevation, cw.cloudiness, cw.fog, cw.wetness) == (70.0, 0.5, 0.0025 + 0.0004 * 10, 0.4)
    for seed, town, rid in KEYS[:8]:
        base = conditions_for(seed, town, rid, 9)
        assert conditions_for(seed, town, rid, 9, t_s=None) == base
        assert conditions_for(seed, town, rid, 9, t_s=120.0, drift=False) == base
        assert conditions_for(seed, town, rid, 9, t_s=0.0) == base  # the drift starts at the route's base
    assert conditions_for(3, "Town01", 4, 17, vary=False, t_s=50.0) == Conditions()


def test_drift_is_smooth_from_frame_to_frame():
    """0.1 s apart: the sun moves 0.025 degrees in azimuth and a few hundredths in elevation, cloudiness and fog
    by at most one quantisation step, wetness by well under a percent; brightness does not change."""
    for seed, town, rid in KEYS:
        for t in np.arange(0.0, 240.0, 1.7):
            a = conditions_for(seed, town, rid, 3, t_s=float(t))
            b = conditions_for(seed, town, rid, 3, t_s=float(t) + 0.1)
            assert _az_diff(b.sun_azimuth, a.sun_azimuth) == pytest.approx(0.1 * SUN_AZIMUTH_RATE, abs=1e-9)
            assert abs(b.sun_elevation - a.sun_elevation) < 0.05
            assert abs(b.cloudiness - a.cloudiness) <= CLOUD_STEP + 1e-9
            assert abs(math.log(b.fog / a.fog)) <= FOG_STEP + 1e-9
            assert abs(b.wetness - a.wetness) < 0.005
            assert b.brightness == a.brightness and b.exposure == a.exposure  # exposure: per frame, not per time


def test_drift_changes_the_weather_over_a_route():
    """Over a 150 s route (900 m at 6 m/s) the sun turns 37.5 degrees and the clouds and fog move clearly."""
    cloud_range, fog_ratio, elev_range = [], [], []
    for seed, town, rid in KEYS:
        cs = [conditions_for(seed, town, rid, 0, t_s=float(t)) for t in np.arange(0.0, 150.5, 2.5)]
        assert _az_diff(cs[-1].sun_azimuth, cs[0].sun_azimuth) == pytest.approx(150.0 * SUN_AZIMUTH_RATE)
        cl = np.array([c.cloudiness for c in cs])
        fog = np.array([c.fog for c in cs])
        el = np.array([c.sun_elevation for c in cs])
        cloud_range.append(np.ptp(cl))
        fog_ratio.append(fog.max() / fog.min())
        elev_range.append(np.ptp(el))
        # every route sees a visible change in the weather, not only the sun's turn
        assert np.ptp(cl) >= 0.06 or fog.max() / fog.min() >= 1.1, (seed, town, rid)
    assert np.median(cloud_range) > 0.15 and np.median(fog_ratio) > 1.2 and np.median(elev_range) > 2.0


def test_drift_is_deterministic_and_seeded():
    w = {"sun_azimuth_angle": 90, "sun_altitude_angle": 45, "cloudiness": 30, "fog_density": 5, "wetness": 50}
    a = conditions_for(0, "Town01", 3, 12, route_weather=w, t_s=80.0)
    assert a == conditions_for(0, "Town01", 3, 12, route_weather=w, t_s=80.0)
    base = conditions_for(0, "Town01", 3, 12, route_weather=w)
    # the same route weather (the same base), other seeds / routes / towns: other drift curves
    others = [conditions_for(1, "Town01", 3, 12, route_weather=w, t_s=80.0), conditions_for(0, "Town01", 4, 12, route_weather=w, t_s=80.0),
              conditions_for(0, "Town02", 3, 12, route_weather=w, t_s=80.0)]
    for o in others:
        assert o.sun_azimuth == a.sun_azimuth  # the sun's turn is the same rate everywhere
        assert (o.sun_elevation, o.cloudiness, o.fog, o.wetness) != (a.sun_elevation, a.cloudiness, a.fog, a.wetness)
    assert (a.sun_elevation, a.cloudiness, a.fog, a.wetness) != (base.sun_elevation, base.cloudiness, base.fog, base.wetness)


def test_drift_stays_in_plausible_bounds_and_quantised():
    """Elevation in [8, 90] degrees, cloudiness in [0, 1], fog in FOG_RANGE, dry routes stay dry; cloudiness and
    log fog move in whole steps from the route's base (the renderer's haze cache reuses runs of frames)."""
    levels = []
    for seed, town, rid in KEYS:
        base = conditions_for(seed, town, rid, 0)
        ts = np.arange(0.0, 600.0, 0.7)
        cs = [conditions_for(seed, town, rid, 0, t_s=float(t)) for t in ts]
        for c in cs:
            assert 8.0 <= c.sun_elevation <= 90.0 and 0.0 <= c.cloudiness <= 1.0
            assert FOG_RANGE[0] - 1e-12 <= c.fog <= FOG_RANGE[1] + 1e-12
            assert (c.wetness == 0.0) == (base.wetness == 0.0)
            steps = (c.cloudiness - base.cloudiness) / CLOUD_STEP
            assert c.cloudiness in (0.0, 1.0) or abs(steps - round(steps)) < 1e-6
            fsteps = math.log(c.fog / base.fog) / FOG_STEP
            assert c.fog in FOG_RANGE or abs(fsteps - round(fsteps)) < 1e-6
        keys = [(c.fog, c.cloudiness) for c in cs[:300]]
        levels.append(sum(a != b for a, b in zip(keys[1:], keys[:-1])) / (len(keys) - 1))
    assert np.mean(levels) < 0.6  # the haze weights change on fewer than 60 % of frames 0.7 s apart


def test_t_s_must_be_finite():
    with pytest.raises(ValueError, match="t_s"):
        conditions_for(0, "Town01", 0, 0, t_s=float("nan"))


def test_rendered_frames_drift_slightly_per_step_and_clearly_over_a_route():
    from bevbench.render.renderer import Renderer

    r = Renderer(synthetic_town(), build_rig(default_rig()), texture_cache=None)
    pose = dict(x=60.0, y=2.0, yaw=0.0)

    def img(t):
        c = conditions_for(2, "Town01", 1, 0, t_s=t)  # one frame number: the same exposure, only the weather moves
        return np.concatenate([v.astype(np.int16).ravel() for v in r.render(pose, c).values()])

    a, b, z = img(60.0), img(60.1), img(180.0)
    step, route = np.abs(b - a).mean(), np.abs(z - a).mean()
    assert step < 1.0 and route > 5.0 * max(step, 0.5), (step, route)
