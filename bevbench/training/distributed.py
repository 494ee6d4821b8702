"""Which process of a distributed (Lightning DDP) run this is, and the hand-over between its ranks.

Lightning starts the other ranks of ``--strategy ddp`` by re-running the same command (or SLURM's ``srun`` /
``torchrun`` start every rank at once). Only global rank 0 may create or write MLflow runs, checkpoints and sweep
state; the other ranks attach to what rank 0 made:

* :func:`global_rank` tells them apart before ``torch.distributed`` is initialised (from the launcher's
  environment: ``RANK``, ``SLURM_PROCID``, ``NODE_RANK`` + ``LOCAL_RANK``);
* :func:`wait_for_file` is the bounded wait of a non-zero rank for a file rank 0 writes (``run.json``,
  ``plan.json``) that gives up when the launcher that started this rank is gone; :func:`attach_run_file` is that
  wait for the ``run.json`` of the run rank 0 creates (``train`` on a rank > 0 attaches to it, never creates one);
* :func:`end_process_group` tears the process group down after a fit, so that rank 0 can evaluate on one
  device (no collective waits for the other ranks) and the next fit of a sweep starts a fresh group.
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Callable

from bevbench.errors import BevbenchError

#: Default bound of a non-zero rank's wait for rank 0 (seconds).
WAIT_S = 600.0
_PARENT_PID = os.getppid()
#: How much older than this process a ``run.json`` may be for a DDP rank > 0 to attach to it (seconds).
RUN_FILE_SLACK_S = 120.0
#: How long a DDP rank > 0 waits for rank 0's ``run.json`` (in a sweep rank 0 first evaluates the previous child).
RUN_FILE_WAIT_S = 3600.0
_STARTED = time.time()


def _env_int(*names: str) -> int:
    for name in names:
        value = os.environ.get(name, "").strip()
        if value.isdigit():
            return int(value)
    return 0


def global_rank() -> int:
    """Global rank of this process; 0 outside distributed training.

    Exact under an initialised ``torch.distributed`` group, ``RANK`` or ``SLURM_PROCID``; otherwise (Lightning's
    own launcher, before the group exists) only zero versus non-zero is meaningful: ``NODE_RANK`` x 1000 +
    ``LOCAL_RANK``.
    """
    try:
        import torch.distributed as dist

        if dist.is_available() and dist.is_initialized():
            return int(dist.get_rank())
    except ImportError:  # pragma: no cover - torch always has torch.distributed on Linux
        pass
    for name in ("RANK", "SLURM_PROCID"):
        value = os.environ.get(name, "").strip()
        if value.isdigit():
            return int(value)
    return _env_int("NODE_RANK", "GROUP_RANK") * 1000 + _env_int("LOCAL_RANK")


def is_global_zero() -> bool:
    """True in the one process that owns MLflow runs, checkpoints and sweep state."""
    return global_rank() == 0


def launcher_alive() -> bool:
    """False once the process that started this one has exited (this process was re-parented)."""
    return os.getppid() == _PARENT_PID


def wait_for_file(path: Path, ready: Callable[[Path], bool] | None = None, *, timeout_s: float = WAIT_S,
                  what: str = "file", field: str | None = None) -> Path:
    """Wait (bounded) until ``path`` exists and ``ready(path)``; a non-zero rank waiting for rank 0.

    Raises :class:`BevbenchError` naming ``path`` after ``timeout_s`` seconds, or at once when the launcher that
    started this rank has exited (rank 0 was killed: nothing will come).
    """
    deadline = time.monotonic() + timeout_s
    while True:
        if path.is_file() and (ready is None or ready(path)):
            return path
        if not launcher_alive():
            raise BevbenchError(f"the launcher (rank 0) exited before writing the {what}", path=path, field=field)
        if time.monotonic() > deadline:
            raise BevbenchError(f"no {what} from rank 0 within {timeout_s:.0f} s (shared runs_dir on every node?)",
                                path=path, field=field)
        time.sleep(0.2)


def end_process_group() -> None:
    """Destroy the default ``torch.distributed`` process group if one is initialised (after a DDP fit)."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def attach_run_file(run_file: Path) -> dict:
    """DDP rank > 0: wait (bounded) for the ``run.json`` rank 0 writes when it creates the run, and read it."""
    fresh = lambda p: p.stat().st_mtime >= _STARTED - RUN_FILE_SLACK_S  # noqa: E731 (not a stale one)
    wait_for_file(run_file, fresh, timeout_s=RUN_FILE_WAIT_S, what="run.json", field="run name")
    return json.loads(run_file.read_text())
