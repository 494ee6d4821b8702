"""Run a long-lived child (the MLflow UI) and end its whole process tree when we are told to stop.

A child's process group is not its tree: MLflow's server starts helpers (uvicorn, and with job execution a job
runner with about ten huey consumers) and any of them may start a new session or outlive its parent, and an
orphan is re-parented to init, out of reach. So:

* :func:`start` makes this process a *child subreaper* (Linux ``prctl(PR_SET_CHILD_SUBREAPER)``): orphaned
  descendants are re-parented to us, so ``psutil.Process().children(recursive=True)`` is always the whole
  tree; the direct child gets ``PR_SET_PDEATHSIG`` = SIGTERM, so it is told to stop even if we are SIGKILLed;
* :func:`serve` starts it and waits (a 4 Hz ``poll``, nothing else: idle costs no measurable CPU) until it exits
  or SIGINT / SIGTERM arrives (further signals while stopping are absorbed, so a SIGINT followed by a SIGTERM
  does not interrupt the shutdown), then :func:`stop_tree`: SIGTERM to every process of the tree, SIGKILL to
  what is left after ``grace_s`` (5 s), reaping them all: at most ``grace_s + 4`` seconds, under 10 s.
"""
from __future__ import annotations

import ctypes
import signal
import subprocess
import time
from typing import Callable, Sequence

PR_SET_PDEATHSIG = 1
PR_SET_CHILD_SUBREAPER = 36
#: Seconds between SIGTERM to the tree and SIGKILL to what is left.
GRACE_S = 5.0


def _prctl(option: int, value: int) -> bool:
    try:
        return ctypes.CDLL(None, use_errno=True).prctl(option, value, 0, 0, 0) == 0
    except (OSError, AttributeError):  # not Linux
        return False


def _child_setup() -> None:  # runs in the child between fork and exec
    _prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM))


def start(cmd: Sequence[str], *, env: dict[str, str] | None = None) -> subprocess.Popen:
    """Start ``cmd`` in its own session with this process as the subreaper of everything it starts."""
    _prctl(PR_SET_CHILD_SUBREAPER, 1)
    return subprocess.Popen(list(cmd), env=env, start_new_session=True, preexec_fn=_child_setup)


def stop_tree(proc: subprocess.Popen, grace_s: float = GRACE_S) -> None:
    """SIGTERM to ``proc`` and every other descendant of this process, SIGKILL after ``grace_s``; all reaped."""
    import psutil

    me = psutil.Process()
    tree = me.children(recursive=True)
    for p in tree:
        try:
            p.terminate()
        except psutil.NoSuchProcess:
            pass
    _, alive = psutil.wait_procs(tree, timeout=grace_s)
    for _ in range(3):  # what ignored SIGTERM, and anything started while the tree shut down
        alive = {p.pid: p for p in alive + me.children(recursive=True)}.values()
        if not alive:
            break
        for p in alive:
            try:
                p.kill()
            except psutil.NoSuchProcess:
                pass
        _, alive = psutil.wait_procs(list(alive), timeout=1.0)
    try:
        proc.wait(timeout=1.0)
    except subprocess.TimeoutExpired:  # pragma: no cover (killed above)
        pass


def serve(cmd: Sequence[str], *, env: dict[str, str] | None = None, on_start: Callable[[subprocess.Popen], None] | None = None,
          grace_s: float = GRACE_S) -> int:
    """:func:`start` ``cmd`` (then ``on_start(proc)``) and wait for it or for SIGINT / SIGTERM, then
    :func:`stop_tree`. The signal handlers are installed before the child starts, so no signal slips between.
    Returns the child's exit code, or 0 when we were told to stop."""
    stop: list[int] = []

    def on_signal(signum, _frame) -> None:
        stop.append(signum)

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    proc = None
    try:
        proc = start(cmd, env=env)
        if on_start:
            on_start(proc)
        while not stop and proc.poll() is None:
            time.sleep(0.25)
    finally:
        if proc is not None:
            stop_tree(proc, grace_s)
        for s, handler in old.items():
            signal.signal(s, handler)
    return 0 if stop else int(proc.returncode or 0)
