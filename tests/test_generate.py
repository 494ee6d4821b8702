"""Dataset generator: exact frame allocation, determinism across worker counts, kill-and-resume equality."""
import hashlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bevbench.config import resolve
from bevbench.data import format as fmt
from bevbench.data.generate import allocate_frames, frame_positions, generate_dataset
from bevbench.errors import BevbenchError

REPO = Path(__file__).resolve().parents[1]
# one small town only (Town02) keeps these tests fast
TINY = ["--set", "generate.train=Town02:00-01", "--set", "generate.val=Town02:02", "--set", "generate.test=Town02:03",
        "--set", "generate.frames_train=10", "--set", "generate.frames_val=3", "--set", "generate.frames_test=3"]


def _overrides(extra=()):
    args = TINY + list(extra)
    return dict(a.split("=", 1) for a in args[1::2])


def checksums(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha1(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*")) if p.is_file()}


def test_allocate_frames_is_exact_and_proportional():
    lengths = [737.0, 989.0, 1011.0, 927.0, 921.0, 901.0, 834.0, 759.0, 798.0]
    counts = allocate_frames(lengths, 19287)
    assert sum(counts) == 19287
    per_m = [c / L for c, L in zip(counts, lengths)]
    assert max(per_m) - min(per_m) < 2.0 / min(lengths)  # same spacing up to one frame
    assert sum(allocate_frames([914.0], 2000)) == 2000
    assert sum(allocate_frames([914, 874, 798, 740, 657, 996, 731, 927, 782, 816], 25376)) == 25376
    assert allocate_frames([100.0, 100.0], 5, cap=2) == [2, 2]
    with pytest.raises(BevbenchError):
        allocate_frames([100.0, 0.0], 5)
    s = frame_positions(100.0, 4)
    assert s.tolist() == [12.5, 37.5, 62.5, 87.5]


def test_paper_preset_frame_counts():
    cfg = resolve("paper")
    assert (cfg.generate.frames_train, cfg.generate.frames_val, cfg.generate.frames_test) == (19287, 2000, 25376)


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("texcache")


@pytest.fixture(scope="module")
def reference(tmp_path_factory, cache_dir):
    """An uninterrupted single-worker run."""
    out = tmp_path_factory.mktemp("ref") / "ds"
    res = generate_dataset(resolve("smoke", _overrides()), out, workers=1, progress=False, texture_cache=cache_dir)
    return out, res


def test_generated_dataset_layout_and_counts(reference):
    out, res = reference
    assert {k: v["frames"] for k, v in res["summary"].items()} == {"train": 10, "val": 3, "test": 3}
    assert res["summary"]["train"]["images"] == 40
    meta = fmt.read_manifest(out)
    assert meta["cameras"] == ["left", "front", "right", "rear"] and meta["splits"]["train"]["frames"] == 10
    rdir = fmt.route_dir(out, "Town02", 0)
    index = fmt.read_index(rdir)
    cal = fmt.read_calibration(rdir)
    planned = {r["route"]: r["frames"] for r in meta["splits"]["train"]["routes"]}
    assert len(index) == planned[0] and index["frame"].tolist() == list(range(planned[0]))
    img = fmt.read_image(fmt.image_path(rdir, "front", 0))
    assert img.shape == (cal["front"]["height"], cal["front"]["width"], 3)
    bev = fmt.read_bev(fmt.bev_path(rdir, 0))
    assert bev.shape == (3, 48, 48) and bev[0].any()  # smoke BEV grid, road visible
    assert fmt.read_trajectory(fmt.trajectory_path(rdir, 0)).any()
    # the frames are spaced evenly in driving time (the driven ego), so their progress grows
    t, s = index["t_s"].to_numpy(), index["s_m"].to_numpy()
    assert abs((t[1] - t[0]) - (t[-1] - t[-2])) < 1e-3 and s[-1] > s[0]


def test_two_workers_give_byte_identical_dataset(reference, tmp_path, cache_dir, monkeypatch):
    """Two workers write the same bytes as one; they are not forked from this (threaded) process, and the world
    pickle they load from (in the dataset folder) is removed afterwards."""
    import tempfile
    import threading

    out, _ = reference

    def no_fork():
        raise AssertionError("the render pool forked the calling process")

    monkeypatch.setattr(os, "fork", no_fork)
    worlds = set(Path(tempfile.gettempdir()).glob("bevbench-world-*"))
    stop = threading.Event()
    busy = threading.Thread(target=stop.wait, daemon=True)  # a thread alive in the parent while the pool starts
    busy.start()
    other = tmp_path / "ds2"
    try:
        generate_dataset(resolve("smoke", _overrides()), other, workers=2, progress=False, texture_cache=cache_dir)
    finally:
        stop.set()
    assert checksums(other) == checksums(out)  # every file, dot files included: no .world-*.tmp left
    assert set(Path(tempfile.gettempdir()).glob("bevbench-world-*")) == worlds


def test_other_seed_changes_images_and_reusing_the_folder_is_an_error(reference, tmp_path, cache_dir):
    out, _ = reference
    with pytest.raises(BevbenchError, match="other settings"):
        generate_dataset(resolve("smoke", _overrides(["--set", "generate.seed=5"])), out, workers=1, progress=False, texture_cache=cache_dir)
    other = tmp_path / "seed5"
    cfg = resolve("smoke", _overrides(["--set", "generate.seed=5", "--set", "generate.train=Town02:00", "--set", "generate.val=",
                                        "--set", "generate.test=", "--set", "generate.frames_train=2"]))
    generate_dataset(cfg, other, workers=1, progress=False, texture_cache=cache_dir)
    a = fmt.image_path(fmt.route_dir(out, "Town02", 0), "front", 0).read_bytes()
    b = fmt.image_path(fmt.route_dir(other, "Town02", 0), "front", 0)
    assert b.is_file() and b.read_bytes() != a  # other lighting (and spacing)


def kill_midway_then_rerun(cmd: list[str], env: dict, out: Path, ref: Path, min_jpgs: int, poll_s: float = 0.05) -> None:
    """Start ``cmd`` (a generate run into ``out``), SIGKILL its process group once ``min_jpgs`` images are on
    disk, check it really was interrupted, rerun it to the end and check ``out`` equals the reference ``ref``
    (checksums.csv included: the kept frames' entries are hashed from their files)."""
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    deadline = time.time() + 240
    try:
        while time.time() < deadline:  # kill once some frames are on disk but the run is not finished
            if len(list(out.rglob("*.jpg"))) >= min_jpgs or proc.poll() is not None:
                break
            time.sleep(poll_s)
        assert proc.poll() is None, f"finished before it could be killed: {proc.stderr.read().decode()[-500:]}"
        os.killpg(proc.pid, signal.SIGKILL)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    assert checksums(out) != checksums(ref)  # really interrupted
    done = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-800:]
    assert checksums(out) == checksums(ref)


def test_kill_and_resume_equals_uninterrupted_run(reference, tmp_path, cache_dir):
    ref, _ = reference
    out = tmp_path / "killed"
    env = dict(os.environ, BEVBENCH_CACHE=str(cache_dir.parent / "cli-cache"), PYTHONPATH=str(REPO))
    cmd = [sys.executable, "-m", "bevbench.cli", "generate", "--preset", "smoke", "--out", str(out), "--workers", "2", "--quiet", *TINY]
    kill_midway_then_rerun(cmd, env, out, ref, min_jpgs=12)
    from bevbench.data.check import check_dataset

    problems, counts = check_dataset(out, decode=False)
    assert not problems and counts["routes_without_checksums"] == 0 and counts["verified_files"] == counts["files"] - counts["routes"]
    again = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)  # complete: no-op
    assert again.returncode == 0 and checksums(out) == checksums(ref)


def test_cli_bad_input_is_one_line_exit_2(tmp_path):
    r = subprocess.run([sys.executable, "-m", "bevbench.cli", "generate", "--preset", "smoke", "--out", str(tmp_path / "x"),
                        "--xodr-dir", str(tmp_path / "nope")], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--xodr-dir" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def _footprint_to_path_m(footprint, path):
    """Distance (metres) from a footprint polygon to a polyline, independently of the renderer: the polygon
    boundary sampled every 2 cm against every path segment (plus 0 when a path point lies inside)."""
    import numpy as np

    fp = np.asarray(footprint, float)
    edges = [fp[i] + np.linspace(0, 1, 200)[:, None] * (fp[(i + 1) % len(fp)] - fp[i]) for i in range(len(fp))]
    q = np.concatenate(edges)  # [N,2]
    a, b = path[:-1], path[1:]
    ab = b - a
    t = np.clip(((q[:, None, :] - a[None]) * ab[None]).sum(-1) / np.maximum((ab**2).sum(-1), 1e-12)[None], 0, 1)
    d = np.hypot(*(a[None] + t[..., None] * ab[None] - q[:, None, :]).transpose(2, 0, 1)).min()
    lo, hi = fp.min(0), fp.max(0)
    inside = np.any(np.all((path >= lo) & (path <= hi), axis=1))  # the cars are axis-aligned or nearly so
    return 0.0 if inside and d < 2.0 else float(d)


def test_parked_vehicles_never_block_the_route(cache_dir):
    """Per route of the plan, the generator hides exactly the parked cars within 1.5 m of its dense path."""
    from bevbench.data.generate import build_world

    world = build_world(resolve("smoke", _overrides()), texture_cache=cache_dir)
    n_hidden = 0
    for (town, rid), route in world.routes.items():
        scene = world.renderers[town].scene
        hidden = world.hidden[(town, rid)]
        for i, o in enumerate(scene):
            if o.kind != "vehicle":
                assert not hidden[i]
                continue
            d = _footprint_to_path_m(o.footprint, route.xy)
            if abs(d - 1.5) > 0.03:  # away from the threshold the two computations must agree
                assert bool(hidden[i]) == (d < 1.5), (town, rid, i, d)
            n_hidden += int(hidden[i])
    assert n_hidden > 0  # the towns do put cars in the lanes these routes drive


def test_show_sample_figure(reference, tmp_path):
    """The sample figure: binary panels are the channel colour on a dark background (same for input and
    targets), the PNG is written, a frame that does not exist is a user error naming --frame."""
    import numpy as np

    from bevbench.data.sample_figure import PANEL_BACKGROUND, PANEL_COLOURS, binary_panel, show_sample

    m = np.array([[0, 1], [1, 0]], np.uint8)
    rgb = binary_panel(m, PANEL_COLOURS["lane"])
    np.testing.assert_allclose(rgb[0, 1], PANEL_COLOURS["lane"])
    np.testing.assert_allclose(rgb[0, 0], PANEL_BACKGROUND)
    assert max(PANEL_BACKGROUND) < 0.2 and all(max(c) > 0.5 for c in PANEL_COLOURS.values())  # dark vs bright
    out, _ = reference
    png = show_sample(out, 1, tmp_path / "fig.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(BevbenchError, match="--frame"):
        show_sample(out, 999, tmp_path / "bad.png")


def test_driven_frames_in_the_index_and_manifest(reference):
    """The default driver is the study's: off-centre poses in index.csv, per-split statistics in dataset.json."""
    import numpy as np

    out, _ = reference
    meta = fmt.read_manifest(out)
    assert meta["driver"]["name"] == "study" and meta["bev"]["labels"] == "study"
    st = meta["driver"]["stats"]["train"]
    assert st["frames"] == 10 and 0 < st["offset_max_m"] <= 1.2 and st["heading_err_p95_deg"] <= 15.0
    idx = fmt.read_index(fmt.route_dir(out, "Town02", 0))
    assert {"t_s", "offset_m", "heading_err_deg", "speed_mps"} <= set(idx.columns)
    assert np.all(np.diff(idx["t_s"]) > 0) and np.all(np.diff(idx["s_m"]) > 0)
    assert np.abs(idx["offset_m"]).max() > 0.0


def test_repeated_routes_files_and_town_all(carla_data, tmp_path, cache_dir):
    """CARLA's own Town01 + routes_training.xml beside a second town from another routes file (the leaderboard
    keeps Town02 in routes_testing.xml): --routes twice, test split Town02:all, --xodr-dir with both maps."""
    import shutil

    from bevbench.towns import embedded_xodr, load_routes, load_town, write_routes_xml

    maps = tmp_path / "maps"
    maps.mkdir()
    shutil.copy(carla_data / "Town01.xodr", maps / "Town01.xodr")
    (maps / "Town02.xodr").write_text(embedded_xodr("Town02"))
    town02 = load_town("Town02", xodr=maps / "Town02.xodr")
    testing = tmp_path / "routes_testing.xml"
    write_routes_xml(load_routes(town02, None, [3, 5]), testing)
    out = tmp_path / "ds"
    args = ["--set", "generate.train=Town01:01", "--set", "generate.val=Town01:00", "--set", "generate.test=Town02:all",
            "--set", "generate.frames_train=2", "--set", "generate.frames_val=1", "--set", "generate.frames_test=2"]
    env = dict(os.environ, BEVBENCH_CACHE=str(cache_dir.parent / "cli-cache"), PYTHONPATH=str(REPO))
    r = subprocess.run([sys.executable, "-m", "bevbench.cli", "generate", "--preset", "smoke", "--out", str(out), "--quiet",
                        "--xodr-dir", str(maps), "--routes", str(carla_data / "routes_training.xml"), "--routes", str(testing), *args],
                       cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-800:]
    meta = fmt.read_manifest(out)
    assert [x["route"] for x in meta["splits"]["test"]["routes"]] == [3, 5]
    assert meta["towns_source"] == "opendrive-files" and "routes_testing.xml" in meta["routes_source"]
    assert (fmt.route_dir(out, "Town01", 1) / fmt.INDEX).is_file() and (fmt.route_dir(out, "Town02", 5) / fmt.INDEX).is_file()
    # the same town and route id in two files is a one-line error naming the file
    r = subprocess.run([sys.executable, "-m", "bevbench.cli", "generate", "--preset", "smoke", "--out", str(tmp_path / "dup"), "--quiet",
                        "--xodr-dir", str(maps), "--routes", str(testing), "--routes", str(testing), *args],
                       cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "routes_testing.xml" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_route_list_all_needs_known_routes():
    from bevbench.config import parse_route_list, route_list_towns

    assert parse_route_list("Town02:all", {"Town02": [4, 1]}) == [("Town02", 1), ("Town02", 4)]
    assert route_list_towns("Town01:01-02,Town02:all") == {"Town01": [1, 2], "Town02": None}
    with pytest.raises(BevbenchError, match="all"):
        parse_route_list("Town02:all")
