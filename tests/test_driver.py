"""The driven ego: the expert noiser's behaviour, seeded noise, and driven poses inside the lane on every route."""
import numpy as np
import pytest

from bevbench.config import resolve
from bevbench.data.frames import drive_for, frame_states
from bevbench.towns import load_routes, load_town
from bevbench.towns.driver import STUDY_STEER, STUDY_THROTTLE, DriverParams, ExpertNoiser, drive_route, drive_stats

LIMIT_OFFSET_M = 1.2
LIMIT_HEADING_DEG = 15.0


@pytest.mark.parametrize("spec", [STUDY_STEER, STUDY_THROTTLE], ids=["steer", "throttle"])
def test_expert_noiser_ramps_caps_and_recovers(spec):
    dt = 0.05
    nz = ExpertNoiser(spec, np.random.default_rng(3))
    trace, states = [], []
    for _ in range(int(3600 / dt)):  # one simulated hour
        trace.append(nz.step(dt))
        states.append(nz.state)
    x = np.array(trace)
    states = np.array(states)
    slope = np.abs(np.diff(x)) / dt
    assert slope.max() <= spec.rate_per_intensity * (spec.intensity + spec.jitter) + 1e-9  # linear ramp, bounded rate
    assert np.abs(x).max() <= spec.cap + 1e-12 and np.abs(x).max() > 0.5 * min(spec.cap, 0.03 * spec.intensity * spec.min_s)
    starts = np.flatnonzero((states[1:] == "up") & (states[:-1] == "idle")) + 1
    ends = np.flatnonzero((states[1:] == "idle") & (states[:-1] != "idle")) + 1
    assert len(starts) > 50
    # every event ends at zero: idle means no offset
    assert np.all(x[states == "idle"] == 0.0)
    # ramp-up time within min + [0.5, 2.0] s
    up_len = np.array([np.argmax(states[a:] != "up") for a in starts[:-1]]) * dt
    assert up_len.min() >= spec.min_s + 0.5 - 2 * dt and up_len.max() <= spec.min_s + 2.0 + 2 * dt
    # events per minute: a start rate of frequency / 60 per second while idle
    idle_s = (states == "idle").sum() * dt
    assert abs(len(starts) / idle_s * 60.0 - spec.frequency) < 0.2 * spec.frequency
    assert len(ends) >= len(starts) - 1
    # both signs occur
    peaks = [x[a: b].max() if abs(x[a: b].max()) > abs(x[a: b].min()) else x[a: b].min() for a, b in zip(starts, ends[ends > starts[0]])]
    assert min(peaks) < 0 < max(peaks)


@pytest.fixture(scope="module")
def town_routes():
    out = []
    for name in ("Town01", "Town02"):
        town = load_town(name)
        out += load_routes(town)
    return out


def test_driven_pose_stays_in_lane_on_every_route(town_routes):
    p = DriverParams()
    moved = []
    for route in town_routes:
        d = drive_route(route, p, [0, route.route_id])
        st = drive_stats(d.col("offset"), d.col("heading_err"))
        where = f"{route.town} route {route.route_id}"
        assert st["offset_max_m"] <= LIMIT_OFFSET_M, where
        assert st["heading_err_p95_deg"] <= LIMIT_HEADING_DEG, where
        assert st["heading_err_max_deg"] <= 20.0, where  # the worst: a noise spike in a tight turn
        assert d.col("s")[-1] >= route.length_m - 0.3  # the route is driven to its end
        v = d.col("speed")
        assert v.max() <= p.speed_mps + 2.0 and np.percentile(v, 50) > 4.5  # about 6 m/s, throttle noise around it
        moved.append(st["off_centre_share"])
    assert np.mean(moved) > 0.25  # off the lane centre (> 0.1 m) in a real share of frames


def test_real_carla_town01_routes(carla_data):
    town = load_town("Town01", xodr=carla_data / "Town01.xodr")
    for route in load_routes(town, carla_data / "routes_training.xml", list(range(10))):
        d = drive_route(route, DriverParams(), [0, route.route_id])
        st = drive_stats(d.col("offset"), d.col("heading_err"))
        assert st["offset_max_m"] <= LIMIT_OFFSET_M and st["heading_err_p95_deg"] <= LIMIT_HEADING_DEG, route.route_id


def test_noise_is_seeded_and_changes_with_the_seed(town_routes):
    route = town_routes[0]
    a = drive_route(route, DriverParams(), [0, 1])
    b = drive_route(route, DriverParams(), [0, 1])
    c = drive_route(route, DriverParams(), [1, 1])
    np.testing.assert_array_equal(a.states, b.states)
    n = min(len(a.states), len(c.states))
    assert np.abs(a.col("offset")[:n] - c.col("offset")[:n]).max() > 0.2
    # without noise the agent stays on the lane centre (kinematic corner cutting only)
    quiet = drive_route(route, DriverParams(steer=None, throttle=None), [0, 1])
    assert np.abs(quiet.col("offset")).max() < 0.45 and np.percentile(np.abs(quiet.col("offset")), 50) < 0.02


def test_frame_states_rails_and_study(town_routes):
    route = town_routes[1]
    cfg = resolve("smoke", {"generate.driver": "rails"})
    rails = frame_states(cfg, route, 50, drive_for(cfg, route))
    assert np.all(rails["offset_m"] == 0) and np.allclose(np.diff(rails["s_m"]), route.length_m / 50)
    cfg = resolve("smoke")
    assert cfg.generate.driver == "study"
    drive = drive_for(cfg, route)
    st = frame_states(cfg, route, 50, drive)
    # frames uniform in driving time, so their spacing follows speed
    assert np.allclose(np.diff(st["t_s"]), drive.duration_s / 50)
    ds = np.diff(st["s_m"])
    assert np.all(ds > 0) and ds.std() > 0.01
    assert np.abs(st["offset_m"]).max() > 0.05
