"""Shared fixtures. Real CARLA files live in ../shared/data/carla/ (never copied into the repo)."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
CARLA_DATA = Path(os.environ.get("BEVBENCH_CARLA_DATA", REPO.parent / "shared" / "data" / "carla"))


@pytest.fixture(scope="module")
def one_torch_thread():
    """Tiny models on a shared 2-core box: one intra-op thread avoids OpenMP spin-wait under contention (7x)."""
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


@pytest.fixture(scope="session")
def carla_data() -> Path:
    """Folder with CARLA's Town01.xodr and routes_training.xml; skips the test when absent."""
    if not (CARLA_DATA / "Town01.xodr").is_file() or not (CARLA_DATA / "routes_training.xml").is_file():
        pytest.skip(f"real CARLA files not found in {CARLA_DATA} (set BEVBENCH_CARLA_DATA)")
    return CARLA_DATA


@pytest.fixture(scope="session")
def smoke_sweep(tmp_path_factory) -> dict:
    """One real smoke sweep shared by the end-to-end tests (report, notebooks): ``bevbench generate --preset
    smoke`` then ``bevbench sweep --preset smoke`` (six children, trained and evaluated on Town01 and Town02).

    Returns {"data": dataset dir, "uri": sqlite tracking URI, "runs": runs dir, "parent": parent run id}.
    Takes a few minutes on 2 cores; run once per session.
    """
    import mlflow

    from bevbench.cli import main

    root = tmp_path_factory.mktemp("smoke_sweep")
    data, runs, uri = root / "data", root / "runs", f"sqlite:///{root / 'mlflow.db'}"
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    assert main(["generate", "--preset", "smoke", "--out", str(data)]) == 0
    assert main(["sweep", "--preset", "smoke", "--data", str(data), "--tracking-uri", uri, "--runs-dir", str(runs)]) == 0
    client = mlflow.MlflowClient(uri)
    exps = [e.experiment_id for e in client.search_experiments()]
    parents = client.search_runs(exps, "tags.`bevbench.sweep` = '1'")
    assert len(parents) == 1
    return {"data": data, "uri": uri, "runs": runs, "parent": parents[0].info.run_id}


def pytest_configure(config):
    """Under pytest-xdist (README: ``-n 2``) each worker process gets one torch / OpenMP thread: two workers on a
    2-core box with two threads each oversubscribe the cores and OpenMP's spin-wait makes that several times slower."""
    if os.environ.get("PYTEST_XDIST_WORKER"):
        os.environ["OMP_NUM_THREADS"] = "1"
        os.environ["MKL_NUM_THREADS"] = "1"


def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist (``--dist loadgroup``) a test file's tests run on one worker, so its module-scoped
    fixtures are built once, not once per worker; the tests on the shared smoke sweep, from whatever file, run
    together on one worker, so the sweep is built once per session."""
    for item in items:
        uses_sweep = "smoke_sweep" in getattr(item, "fixturenames", ())
        item.add_marker(pytest.mark.xdist_group("smoke_sweep" if uses_sweep else item.nodeid.split("::")[0]))
