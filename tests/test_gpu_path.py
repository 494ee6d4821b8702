"""The GPU check's path imports only torch, torchvision, lightning, timm and torchmetrics (issue: a short GPU loan).

``python benchmarks/train.py --preset paper --accelerator gpu`` and ``python benchmarks/models.py --preset paper
--device cuda`` must run on a bare machine that has only those packages (and what they pull in) installed. Here,
on CPU and the smoke preset, both scripts run in a subprocess whose ``sys.path`` holds only those distributions:
``python -S`` (no site-packages) with a folder of links to the files of exactly the requirement closure of the
five packages (metadata included, so libraries probing for optional packages see what a bare machine shows), plus
a ``sys.meta_path`` finder that records every attempt to import mlflow, carla, albumentations, cv2 or pandas and
who made it: none may come from the project's code (torch probes pandas optionally; that is torch's business).
"""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
ROOTS = ("torch", "torchvision", "lightning", "timm", "torchmetrics")
WATCHED = ("mlflow", "carla", "albumentations", "cv2", "pandas")


def requirement_closure(roots=ROOTS) -> set[str]:
    """Distribution names needed by ``roots`` (their non-extra requirements, recursively, markers evaluated)."""
    from packaging.requirements import Requirement
    from packaging.utils import canonicalize_name

    seen: set[str] = set()
    todo = list(roots)
    while todo:
        name = canonicalize_name(todo.pop())
        if name in seen:
            continue
        try:
            dist = metadata.distribution(name)
        except metadata.PackageNotFoundError:
            continue  # an optional platform package that this machine does not have
        seen.add(name)
        for text in dist.requires or []:
            req = Requirement(text)
            if req.marker is not None and ("extra" in str(req.marker) or not req.marker.evaluate()):
                continue
            todo.append(req.name)
    return seen


def bare_site(dst: Path, dists: set[str]) -> Path:
    """A folder of symlinks to the top-level files (packages, modules, .dist-info) of ``dists`` only."""
    dst.mkdir(parents=True, exist_ok=True)
    for name in dists:
        dist = metadata.distribution(name)
        base = Path(dist.locate_file(""))
        for top in {Path(f).parts[0] for f in dist.files or []}:
            src = base / top
            if top not in ("..", "__pycache__") and src.exists() and not (dst / top).exists():
                (dst / top).symlink_to(src)
    return dst


DRIVER = r"""
import importlib.abc, json, runpy, sys, traceback
watched, seen = {watched!r}, []

class Watch(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in watched:  # who asks: the innermost frame outside importlib
            frames = [f for f in traceback.extract_stack() if "importlib" not in f.filename and "<frozen" not in f.filename]
            seen.append([name, f"{{frames[-2].filename}}:{{frames[-2].lineno}}" if len(frames) > 1 else "?"])
        return None  # the bare sys.path decides; this only records

sys.meta_path.insert(0, Watch())
for script, argv in {runs!r}:
    sys.argv = [script, *argv]
    try:
        runpy.run_path(script, run_name="__main__")
    except SystemExit as exc:
        assert not exc.code, f"{{script}} exited {{exc.code}}"
mods = sorted({{m.split(".")[0] for m in sys.modules}})
print("GPU-PATH " + json.dumps({{"attempted": seen, "loaded": mods}}))
"""


def test_benchmarks_run_with_only_the_five_packages(tmp_path):
    dists = requirement_closure()
    assert {"torch", "lightning", "timm", "torchmetrics", "torchvision"} <= dists
    assert not {"mlflow", "carla", "albumentations", "pandas", "opencv-python-headless", "rich"} & dists
    site = bare_site(tmp_path / "site", dists)
    runs = [
        (str(REPO / "benchmarks" / "train.py"),
         ["--preset", "smoke", "--accelerator", "cpu", "--steps", "2", "--warmup", "1", "--val-steps", "2",
          "--models", "unet-4cam", "--out", str(tmp_path / "train.json")]),
        (str(REPO / "benchmarks" / "models.py"),
         ["--preset", "smoke", "--device", "cpu", "--iters", "1", "--rounds", "1", "--train-steps", "1",
          "--only", "unet-4cam", "--out", str(tmp_path / "models.json")]),
    ]
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "VIRTUAL_ENV"))}
    env.update(PYTHONPATH=f"{site}{os.pathsep}{REPO}", OMP_NUM_THREADS="1", PYTHONNOUSERSITE="1")
    proc = subprocess.run([sys.executable, "-S", "-c", DRIVER.format(watched=WATCHED, runs=runs)], env=env,
                          cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout.split("GPU-PATH ", 1)[1])
    ours = [(name, where) for name, where in report["attempted"] if where.startswith(str(REPO))]
    assert ours == [], f"the project imports these on the GPU path: {ours}"
    assert not {*WATCHED, "rich"} & set(report["loaded"])
    assert re.search(r"unet-4cam: [\d.]+ s/step.*projected smoke run: 1 epochs x 4 steps", proc.stdout), proc.stdout
    assert re.search(r"unet-4cam: [\d.]+ s/step \(batch 4\) -> projected 1-epoch smoke run", proc.stdout), proc.stdout
    train = json.loads((tmp_path / "train.json").read_text())["unet-4cam"]
    assert train["s_per_step"] > 0 and train["steps_timed"] == 2 and train["steps_per_epoch"] == 4
    assert train["projected_s"] >= 4 * train["s_per_step"] - 0.1  # 1 epoch x 4 steps (+ validation)
    models = json.loads((tmp_path / "models.json").read_text())["unet-4cam"]
    assert models["device"] == "cpu" and models["train_s_per_step"] > 0


def test_the_bare_site_really_hides_the_rest(tmp_path):
    """The harness itself: in the bare environment mlflow is not importable (so the test above can fail)."""
    site = bare_site(tmp_path / "site", requirement_closure())
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "VIRTUAL_ENV"))}
    env.update(PYTHONPATH=f"{site}{os.pathsep}{REPO}", PYTHONNOUSERSITE="1")
    code = "import importlib.util as u; print([m for m in ('mlflow', 'pandas', 'cv2', 'timm') if u.find_spec(m)])"
    out = subprocess.run([sys.executable, "-S", "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert out.stdout.strip() == "['timm']", out.stderr
    with pytest.raises(subprocess.CalledProcessError):
        subprocess.run([sys.executable, "-S", "-c", "import bevbench.data.format"], env=env, check=True,
                       capture_output=True, timeout=120)
