"""End to end scene shift: a tiny Town02 smoke dataset generated twice, clean and at night
(``generate.force_weather``), a one-child smoke sweep trained on the clean one, and ``bevbench robustness
--scene night=DIR``: the night dataset is accepted (same frames) and gives a ``night`` row.

Two routes x 2 frames each, one UNet child of 1 step: well under a minute on 2 cores.
"""
from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from bevbench.data import format as fmt

TINY = ["--set", "generate.train=Town02:00", "--set", "generate.val=Town02:01", "--set", "generate.test=",
        "--set", "generate.frames_train=2", "--set", "generate.frames_val=2"]
NIGHT = ["--set", "generate.force_weather=sun_altitude_angle=-30,cloudiness=10"]
GRID = [{"model": "unet", "cameras": 4, "loss": "l1"}]


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> dict:
    import os

    from bevbench.cli import main

    root = tmp_path_factory.mktemp("robust_scene")
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    clean, night = root / "clean", root / "night"
    assert main(["generate", "--preset", "smoke", "--out", str(clean), "--workers", "1", "--quiet", *TINY]) == 0
    assert main(["generate", "--preset", "smoke", "--out", str(night), "--workers", "1", "--quiet", *TINY, *NIGHT]) == 0
    uri = f"sqlite:///{root / 'mlflow.db'}"
    assert main(["sweep", "--preset", "smoke", "--data", str(clean), "--tracking-uri", uri, "--runs-dir", str(root / "runs"),
                 "--accelerator", "cpu", "--devices", "1", "--set", "train.max_steps=1", "loader.train=Town02:00",
                 "loader.val=Town02:01", f"sweep.grid={json.dumps(GRID)}", 'sweep.evaluate=["Town02=@val"]']) == 0
    return {"root": root, "clean": clean, "night": night, "uri": uri}


def test_night_dataset_is_darker_with_the_same_frames(scene):
    for route in (0, 1):
        a, b = (fmt.read_index(fmt.route_dir(scene[k], "Town02", route)) for k in ("clean", "night"))
        assert a["frame"].tolist() == b["frame"].tolist()
    img = {k: fmt.read_image(fmt.image_path(fmt.route_dir(scene[k], "Town02", 0), "front", 0)) for k in ("clean", "night")}
    assert img["night"].mean() < 0.6 * img["clean"].mean()


def test_robustness_with_a_rendered_night_scene(scene):
    from bevbench.cli import main

    out = scene["root"] / "robust"
    argv = ["robustness", "--town", "Town02", "--tracking-uri", scene["uri"], "--out", str(out), "--scene", f"night={scene['night']}",
            "--corruptions", "jpeg", "night", "--severities", "1", "--workers", "0", "--threads", "1"]
    assert main(argv) == 0
    csv = pd.read_csv(out / "robustness.csv")
    night = csv[(csv["corruption"] == "night") & (csv["variant"] == "all")]
    assert len(night) == 1 and night["group"].iloc[0] == "scene" and bool(night["applicable"].iloc[0])
    assert np.isfinite(night["iou_road"].iloc[0]) and 0.0 <= night["iou_road"].iloc[0] <= 1.0
    js = json.loads((out / "robustness.json").read_text())
    assert js["frames"] == 4 and "night:1" in js["scenes"]
    assert any(p["kind"] == "scene" and p["corruption"] == "night" for p in js["runtime"]["passes"])


def test_a_scene_dataset_with_other_frames_is_refused(scene, tmp_path, capsys):
    from bevbench.cli import main

    other = tmp_path / "other"
    assert main(["generate", "--preset", "smoke", "--out", str(other), "--workers", "1", "--quiet", *TINY[:-2],
                 "--set", "generate.frames_val=1", *NIGHT]) == 0
    argv = ["robustness", "--town", "Town02", "--tracking-uri", scene["uri"], "--out", str(tmp_path / "o"), "--scene", f"night={other}",
            "--corruptions", "night", "--severities", "1", "--workers", "0", "--no-log"]
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--scene night" in err and "frames differ" in err
