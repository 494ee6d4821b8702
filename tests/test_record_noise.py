"""The study's driver noise in the recorder's drive mode (record.noise), against the fake server of test_record."""
from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from bevbench.data.frames import drive_seed
from bevbench.errors import BevbenchError
from bevbench.record.noise import DriveNoise
from bevbench.record.recorder import RouteFollower, project_on_route, to_control
from bevbench.towns.driver import STUDY_STEER, STUDY_THROTTLE, DriverParams, ExpertNoiser, NoiserSpec, drive_route, study_noisers
from bevbench.towns.town import Route
from test_record import FakeServer, fake_frame_pose, fake_layer, make_route, run_job, small_config, tree_digest

DT = 0.05


class LoggingServer(FakeServer):
    """The fake server, logging every command it is sent and every ego state it reports."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self.controls: list[tuple[float, float, float]] = []
        self.states = []

    def control(self, throttle, steer, brake):
        super().control(throttle, steer, brake)
        self.controls.append((throttle, steer, brake))

    def ego_state(self):
        st = super().ego_state()
        self.states.append(st)
        return st


def replay(cfg, route, server: LoggingServer):
    """Per command the server got: the noise-free follower's (u, steer) before clipping at the same ego state,
    and the offsets of a fresh pair of the route's noisers -> [T, 4] (u, steer, steer offset, throttle offset)."""
    follower = RouteFollower.from_config(cfg, fake_layer())
    noisers = study_noisers(drive_seed(cfg.generate.seed, route.town, route.route_id), DriverParams())
    inputs, s = [(fake_frame_pose(route, 0.0), 0.0, 0.0)], 0.0  # the start: route pose at rest (flat fake road)
    for st in server.states:
        s = project_on_route(route, (st.pose["x"], st.pose["y"]), s)[0]
        inputs.append((st.pose, st.speed, s))
    out = []
    for pose, speed, s_m in inputs:
        u, steer = follower.command(route, pose, speed, s_m)
        out.append((u, steer, noisers[0].step(DT), noisers[1].step(DT)))
    return np.array(out)


def long_route(town: str, route_id: int) -> Route:
    """make_route's right turn between a 400 m straight east and 30 m south (about 450 m, 75 s at 6 m/s)."""
    r = make_route(town, route_id)
    pre = np.stack([np.arange(-360.0, 0.0, 1.0), np.zeros(360)], -1) + r.xy[0]
    xy = np.concatenate([pre, r.xy])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    n = len(s)
    return replace(r, xy=xy, s=s, z=np.zeros(n), yaw=np.concatenate([np.zeros(360), r.yaw]),
                   lane_width=np.full(n, 4.0), segment=np.concatenate([np.full(360, "straight"), r.segment]))


def drive_one(tmp_path, route_fn=make_route, **overrides):
    cfg = small_config(**{"record.mode": "drive", **overrides})
    layer = fake_layer()
    layer.load_routes = lambda town, routes_file=None, route_ids=None: [route_fn(town.name, 0)]
    server, _ = run_job(tmp_path, cfg, server=LoggingServer(), layer=layer, spacing_m=2.0, route_ids=[0])
    return cfg, server


def test_noiser_state_round_trips_through_json():
    specs = [STUDY_STEER, STUDY_THROTTLE, NoiserSpec(frequency=0.0, intensity=4.0, min_s=0.5)]  # the last never fires
    for spec in specs:
        ref = ExpertNoiser(spec, np.random.default_rng(11))
        phases = set()
        for n in range(4000):
            ref.step(DT)
            if n % 97 == 0:  # a copy through JSON continues exactly as the original, whatever the phase
                phases.add(ref.state)
                copy = ExpertNoiser.from_state(json.loads(json.dumps(ref.to_state())))
                assert [copy.step(DT) for _ in range(50)] == [ref.step(DT) for _ in range(50)]
                assert copy.to_state() == ref.to_state()
        assert phases == ({"idle"} if spec.frequency == 0 else {"idle", "up", "down"})
    assert json.loads(json.dumps(ExpertNoiser(specs[2], np.random.default_rng(0)).to_state()))["wait"] is None


def test_study_noisers_are_the_generators():
    """The helper gives drive_route's noise: its offsets, stepped at the generator's substep, are the drive's."""
    route = make_route("Town01", 0)
    params = DriverParams()
    seed = drive_seed(0, "Town01", 0)
    d = drive_route(route, params, seed)
    steer, throttle = study_noisers(seed, params)
    dt = params.tick_s / params.substeps
    sn = [steer.step(dt) for _ in range(params.substeps * (len(d.states) - 1))]
    tn = [throttle.step(dt) for _ in range(params.substeps * (len(d.states) - 1))]
    assert np.array_equal(d.col("steer_noise")[1:], sn[params.substeps - 1 :: params.substeps])
    assert np.array_equal(d.col("throttle_noise")[1:], tn[params.substeps - 1 :: params.substeps])
    assert study_noisers(seed, DriverParams(steer=None, throttle=None)) == (None, None)


def test_noise_offsets_on_the_commands(tmp_path):
    cfg, server = drive_one(tmp_path, long_route)
    route = long_route("Town01", 0)
    sent = np.array(server.controls)  # [T, 3] throttle, steer, brake
    r = replay(cfg, route, server)
    assert len(sent) == len(r) == len(server.states) + 1 > 1200  # one command per server tick, and the first
    u, steer, sn, tn = r.T
    # every command is the follower's with the offsets added before clipping (exactly, as drive_route does)
    want = np.array([to_control(a + t, b + s) for a, b, s, t in zip(u, steer, sn, tn)])
    assert np.array_equal(sent, want)
    # ... so it differs from the noise-free follower's command by the offsets wherever nothing clips
    free = np.array([to_control(a, b) for a, b in zip(u, steer)])
    lon_sent, lon_free = sent[:, 0] - sent[:, 2], free[:, 0] - free[:, 2]
    ok = (np.abs(steer + sn) < 1) & (np.abs(steer) < 1)
    np.testing.assert_allclose((sent[:, 1] - free[:, 1])[ok], sn[ok], atol=1e-12)
    ok = (np.abs(u + tn) < 1) & (np.abs(u) < 1)
    assert ok.sum() > 100
    np.testing.assert_allclose((lon_sent - lon_free)[ok], tn[ok], atol=1e-12)
    assert (sent[:, 1] != free[:, 1]).mean() > 0.3 and (lon_sent != lon_free).mean() > 0.3
    assert sn.min() < 0 < sn.max() and tn.min() < 0 < tn.max()  # both signs of both noisers
    assert np.abs(sn).max() > 0.1 and np.abs(tn).max() > 0.3
    # at the default 0.05 s tick the offsets are the generator's, tick for tick (it steps them every 0.05 s)
    gen = drive_route(route, DriverParams(), drive_seed(cfg.generate.seed, "Town01", 0))
    n = min(len(gen.states) - 1, len(sn) // 2)
    assert n > 100
    assert np.array_equal(sn[1::2][:n], gen.col("steer_noise")[1 : n + 1])
    assert np.array_equal(tn[1::2][:n], gen.col("throttle_noise")[1 : n + 1])


def test_noise_moves_the_ego_off_the_lane_centre(tmp_path):
    from bevbench.data import format as fmt

    route = make_route("Town01", 0)
    lat = {}
    for noise in (False, True):
        drive_one(tmp_path / str(noise), **{"record.noise": noise})
        idx = fmt.read_index(fmt.route_dir(tmp_path / str(noise), "Town01", 0))
        lat[noise] = np.abs([project_on_route(route, (x, y), s)[1] for x, y, s in zip(idx.x, idx.y, idx.s_m)])
    assert lat[False].max() < 0.6 and np.mean(lat[False] > 0.1) < 0.35  # only the turn takes it off the centre
    assert lat[True].max() > 0.6 and np.mean(lat[True] > 0.1) > np.mean(lat[False] > 0.1)


def test_same_seed_same_commands_other_seed_other_noise(tmp_path):
    _, a = drive_one(tmp_path / "a")
    _, b = drive_one(tmp_path / "b")
    assert a.controls == b.controls and tree_digest(tmp_path / "a") == tree_digest(tmp_path / "b")
    cfg, c = drive_one(tmp_path / "c", **{"generate.seed": 5})
    assert c.controls != a.controls
    r = replay(cfg, make_route("Town01", 0), c)  # seeded by generate.seed through drive_seed
    assert np.array_equal(np.array(c.controls), [to_control(u + t, s + n) for u, s, n, t in r])


def test_noise_off_is_the_noise_free_follower(tmp_path):
    cfg, server = drive_one(tmp_path, **{"record.noise": False})
    r = replay(cfg, make_route("Town01", 0), server)
    assert np.array_equal(np.array(server.controls), [to_control(u, s) for u, s, _, _ in r])
    from bevbench.data import format as fmt

    assert fmt.read_manifest(tmp_path)["record"]["noise"] is False


def test_resume_with_noise_equals_uninterrupted(tmp_path):
    """Killed anywhere (the noisers idle or mid-event), the resumed recording is byte-identical."""
    cfg = small_config(**{"record.mode": "drive"})
    ref_server, _ = run_job(tmp_path / "ref", cfg, server=LoggingServer(), spacing_m=3.0, route_ids=[0])
    want = tree_digest(tmp_path / "ref")
    phases = set()
    for cut in (0.2, 0.45, 0.8):
        out = tmp_path / f"out{cut}"
        with pytest.raises(BevbenchError, match="tick failed"):
            run_job(out, cfg, server=LoggingServer(fail_at_tick=int(ref_server.ticks * cut)), spacing_m=3.0, route_ids=[0])
        saved = json.loads((out / ".record" / "Town01" / "route_00.json").read_text())["drive"]["noise"]
        phases |= {saved["steer"]["state"], saved["throttle"]["state"]}
        resumed, _ = run_job(out, cfg, server=LoggingServer(), spacing_m=3.0, route_ids=[0])
        assert tree_digest(out) == want, cut
        # the resumed run's commands are the uninterrupted run's last ones, noise included
        assert resumed.controls == ref_server.controls[-len(resumed.controls) :], cut
    assert phases & {"up", "down"}  # at least one cut resumed a noiser mid-event


def test_resume_with_other_noise_setting_is_refused(tmp_path):
    cfg = small_config(**{"record.mode": "drive"})
    with pytest.raises(BevbenchError, match="tick failed"):
        run_job(tmp_path, cfg, server=FakeServer(fail_at_tick=150), spacing_m=3.0, route_ids=[0])
    with pytest.raises(BevbenchError, match="noise") as exc:
        run_job(tmp_path, small_config(**{"record.mode": "drive", "record.noise": False}), spacing_m=3.0, route_ids=[0])
    assert exc.value.field == "noise" and "route_00.json" in str(exc.value)
    with pytest.raises(BevbenchError, match="noise"):
        run_job(tmp_path, small_config(**{"record.mode": "drive", "generate.seed": 3}), spacing_m=3.0, route_ids=[0])


def test_noise_free_progress_file_from_before_the_switch_resumes(tmp_path):
    """A partial drive-mode route recorded before record.noise existed (no noise in its fingerprint or drive
    state) was noise-free: it resumes with record.noise=False and is refused with noise on."""
    cfg = small_config(**{"record.mode": "drive", "record.noise": False})
    ref, _ = run_job(tmp_path / "ref", cfg, spacing_m=3.0, route_ids=[0])
    out = tmp_path / "out"
    with pytest.raises(BevbenchError, match="tick failed"):
        run_job(out, cfg, server=FakeServer(fail_at_tick=150), spacing_m=3.0, route_ids=[0])
    ppath = out / ".record" / "Town01" / "route_00.json"
    old = json.loads(ppath.read_text())
    del old["fingerprint"]["noise"], old["drive"]["noise"]
    ppath.write_text(json.dumps(old))
    with pytest.raises(BevbenchError, match="noise"):
        run_job(out, small_config(**{"record.mode": "drive"}), spacing_m=3.0, route_ids=[0])
    run_job(out, cfg, spacing_m=3.0, route_ids=[0])
    assert tree_digest(out) == tree_digest(tmp_path / "ref")


def test_drive_noise_state_round_trip():
    route = make_route("Town01", 3)
    cfg = small_config(**{"record.mode": "drive"})
    a = DriveNoise.for_route(cfg, route)
    for _ in range(321):
        a.step(DT)
    b = DriveNoise.from_state(json.loads(json.dumps(a.to_state())))
    assert [a.step(DT) for _ in range(500)] == [b.step(DT) for _ in range(500)]
    assert DriveNoise.for_route(small_config(**{"record.noise": False}), route) is None
