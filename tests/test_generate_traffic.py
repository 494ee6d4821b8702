"""Generator with traffic (generate.variant=traffic): actors in the images and the BEV's vehicle / pedestrian
channels, the manifest's traffic entry, byte-identical output for 1 or 2 workers and after kill -9 + resume."""
import os
import sys
from pathlib import Path

import numpy as np
import pytest

from bevbench.config import resolve
from bevbench.data import format as fmt
from bevbench.data.generate import generate_dataset

from test_generate import checksums, kill_midway_then_rerun

REPO = Path(__file__).resolve().parents[1]
TINY = ["--set", "generate.train=Town02:00-01", "--set", "generate.val=", "--set", "generate.test=",
        "--set", "generate.frames_train=24", "--set", "generate.variant=traffic"]
CHANNELS = ["road", "lane", "route", "vehicle", "pedestrian"]


def _overrides(extra=()):
    args = TINY + list(extra)
    return dict(a.split("=", 1) for a in args[1::2])


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("texcache")


@pytest.fixture(scope="module")
def reference(tmp_path_factory, cache_dir):
    out = tmp_path_factory.mktemp("traffic") / "ds"
    res = generate_dataset(resolve("smoke", _overrides()), out, workers=1, progress=False, texture_cache=cache_dir)
    return out, res


def test_traffic_dataset_layout_channels_and_manifest(reference):
    out, res = reference
    meta = fmt.read_manifest(out)
    assert meta["traffic"] == {"vehicles_per_km": 20.0, "pedestrians_per_km": 20.0, "tick_s": 0.1, "channels": ["vehicle", "pedestrian"],
                               "simulated": True}
    assert meta["bev_channels"] == CHANNELS and meta["bev"]["channels"] == CHANNELS
    assert res["timing"]["traffic"] > 0
    seen = np.zeros(2)
    for rid in (0, 1):
        rdir = fmt.route_dir(out, "Town02", rid)
        for k in range(12):
            assert fmt.bev_extra_path(rdir, k).is_file()
            bev = fmt.read_bev(fmt.bev_path(rdir, k), channels=CHANNELS)
            assert bev.shape == (5, 48, 48)
            seen += bev[3:].reshape(2, -1).any(1)
    assert seen[0] > 0 and seen[1] > 0  # vehicles and pedestrians show up in the BEV labels


def test_traffic_two_workers_byte_identical(reference, tmp_path, cache_dir):
    out, _ = reference
    other = tmp_path / "ds2"
    generate_dataset(resolve("smoke", _overrides()), other, workers=2, progress=False, texture_cache=cache_dir)
    assert checksums(other) == checksums(out)


def test_traffic_kill_and_resume_equals_uninterrupted_run(reference, tmp_path, cache_dir):
    ref, _ = reference
    out = tmp_path / "killed"
    env = dict(os.environ, BEVBENCH_CACHE=str(cache_dir.parent / "cli-cache"), PYTHONPATH=str(REPO))
    cmd = [sys.executable, "-m", "bevbench.cli", "generate", "--preset", "smoke", "--out", str(out), "--workers", "2", "--quiet", *TINY]
    kill_midway_then_rerun(cmd, env, out, ref, min_jpgs=8, poll_s=0.02)



def test_no_traffic_cache_outlives_a_run(reference):
    from bevbench.data import generate

    assert generate._TRAFFIC == {}  # a later run in this process (other seed, same route) simulates afresh
