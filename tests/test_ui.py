"""``bevbench ui``: starts the MLflow UI on 127.0.0.1, the sweep's runs are readable through its REST API, it idles
below 5 % of a core, and SIGTERM (or SIGINT then SIGTERM) to its pid alone ends its whole process tree."""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from bevbench.config import resolve
from bevbench.data.format import write_manifest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_sweep import fake_evaluate, fake_train  # noqa: E402  (the sweep tests' train/evaluate doubles)


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _post(url: str, body: dict) -> dict:
    req = urllib.request.Request(url, json.dumps(body).encode(), {"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=10) as resp:
        return json.loads(resp.read())


@pytest.fixture(scope="module")
def ui(tmp_path_factory):
    """A sweep's runs (fake train/evaluate) and ``bevbench ui`` serving them: {"proc", "base", "sweep"}."""
    from rich.console import Console

    from bevbench.sweep import run_sweep

    tmp_path = tmp_path_factory.mktemp("ui")
    data = tmp_path / "data"
    write_manifest(data, {"source": "test"})
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    cfg = resolve("smoke", {"train.runs_dir": str(tmp_path / "runs"), "train.max_steps": 1, "train.experiment": "ui"})
    out = run_sweep(cfg, data, only=["cvt-l1-4cam"], tracking_uri=uri, train_fn=fake_train, evaluate_fn=fake_evaluate,
                    console=Console(quiet=True))

    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "bevbench.cli", "ui", "--port", str(port), "--tracking-uri", uri],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, start_new_session=True,
                            cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])})
    try:
        line = proc.stdout.readline()
        assert f"http://127.0.0.1:{port}" in line
        base = f"http://127.0.0.1:{port}"
        deadline, last = time.monotonic() + 120, None
        while time.monotonic() < deadline:
            assert proc.poll() is None, "mlflow ui exited"
            try:
                with urllib.request.urlopen(f"{base}/health", timeout=2) as resp:
                    if resp.status == 200:
                        break
            except OSError as exc:
                last = exc
            time.sleep(0.5)
        else:
            raise AssertionError(f"MLflow UI not up within 120 s ({last})")
        yield {"proc": proc, "base": base, "sweep": out}
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=15)
        proc.stdout.close()


def test_ui_serves_the_sweep_runs(ui):
    base, out = ui["base"], ui["sweep"]
    exp = json.loads(urllib.request.urlopen(f"{base}/api/2.0/mlflow/experiments/get-by-name?experiment_name=ui",
                                            timeout=10).read())["experiment"]
    runs = _post(f"{base}/api/2.0/mlflow/runs/search", {"experiment_ids": [exp["experiment_id"]], "max_results": 100})["runs"]
    by_id = {r["info"]["run_id"]: r for r in runs}
    assert set(by_id) == {out["parent_run_id"], out["children"][0]["run_id"]}
    child = by_id[out["children"][0]["run_id"]]
    tags = {t["key"]: t["value"] for t in child["data"]["tags"]}
    assert tags["mlflow.parentRunId"] == out["parent_run_id"] and child["info"]["run_name"] == "cvt-l1-4cam"
    assert {m["key"] for m in child["data"]["metrics"]} >= {"Town02/iou_road", "Town01/iou_route"}


def _tree(pid: int) -> list:
    import psutil

    root = psutil.Process(pid)
    return [root] + root.children(recursive=True)


def test_ui_idles_below_5_percent_of_a_core_without_job_runners(ui):
    tree = _tree(ui["proc"].pid)
    names = [" ".join(p.cmdline()) for p in tree]
    assert not any("huey" in n or "_job_runner" in n for n in names), names  # MLflow's job execution is off
    cpu = lambda: sum(sum(p.cpu_times()[:2]) for p in tree)  # noqa: E731 (user + system seconds of the tree)
    c0, t0 = cpu(), time.monotonic()
    time.sleep(10)
    share = (cpu() - c0) / (time.monotonic() - t0)
    assert share < 0.05, f"idle UI used {share:.1%} of a core ({len(tree)} processes)"


def test_ui_sigterm_to_its_pid_alone_ends_the_whole_tree(ui):
    """Last in this module: stops the fixture's UI. SIGTERM to the ``bevbench ui`` pid only (not its group)."""
    import psutil

    proc = ui["proc"]
    tree = _tree(proc.pid)
    assert len(tree) >= 3  # bevbench ui, mlflow ui, uvicorn
    t0 = time.monotonic()
    os.kill(proc.pid, signal.SIGTERM)
    _, alive = psutil.wait_procs(tree, timeout=10)
    assert not alive, f"still running {time.monotonic() - t0:.1f} s after SIGTERM: {alive}"
    assert proc.wait(timeout=1) == 0


#: A child that leaves behind what a process group does not hold: a grandchild in its own session that ignores
#: SIGTERM, and an orphan (its parent exits at once) in its own session, re-parented away from the child.
FAKE_SERVER = """
import subprocess, sys, time
stubborn = "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); time.sleep(600)"
subprocess.Popen([sys.executable, "-c", stubborn], start_new_session=True)
orphaner = "import subprocess, sys; subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(600)'], start_new_session=True)"
subprocess.run([sys.executable, "-c", orphaner])
time.sleep(600)
"""
SUPERVISOR = "import sys; from bevbench import proctree; sys.exit(proctree.serve([sys.executable, '-c', sys.argv[1]], grace_s=2))"


def _groups(procs) -> set[int]:
    """The process groups of ``procs`` (those that have exited meanwhile left out)."""
    out = set()
    for p in procs:
        try:
            out.add(os.getpgid(p.pid))
        except ProcessLookupError:
            pass
    return out


def test_supervisor_ends_orphans_and_sigterm_ignorers_after_sigint_then_sigterm():
    """The user's sequence (Ctrl-C, then a service manager's SIGTERM) on a tree no process group holds."""
    import psutil

    sup = subprocess.Popen([sys.executable, "-c", SUPERVISOR, FAKE_SERVER], start_new_session=True,
                           env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])})
    tree = [psutil.Process(sup.pid)]
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:  # supervisor, child, stubborn, orphan; each below in its own group
            tree = _tree(sup.pid)
            # a forked child shows up before its setsid (start_new_session runs it between fork and exec), and the
            # orphan's parent is still alive (a 5th process) until it exits: wait for exactly the four that stay
            if len(tree) == 4 and len(_groups(tree[1:])) == 3:
                break
            time.sleep(0.1)
        tree = _tree(sup.pid)
        assert len(tree) == 4, [p.cmdline() for p in tree]
        assert len(_groups(tree[1:])) == 3  # three process groups below the supervisor
        t0 = time.monotonic()
        os.kill(sup.pid, signal.SIGINT)
        time.sleep(0.3)
        os.kill(sup.pid, signal.SIGTERM)
        _, alive = psutil.wait_procs(tree, timeout=10)
        assert not alive and time.monotonic() - t0 < 10
        assert sup.wait(timeout=1) == 0
    finally:  # never leave the test's own processes behind
        for p in tree:
            try:
                p.kill()
            except psutil.NoSuchProcess:
                pass
        sup.wait(timeout=10)
