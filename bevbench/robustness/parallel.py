"""``--devices N``: the models of a robustness pass split over N processes (Lightning Fabric, ``ddp_spawn``): N CPU
processes under ``--accelerator cpu``, one process per GPU under ``--accelerator gpu`` (each rank's forwards on its
own device, ``fabric.device``; the collectives over gloo either way, since they only carry the results).

Each rank evaluates its share of the sweep's children (round robin in the paper's model order, so the CVTs
and UNets spread over the ranks) with :func:`bevbench.robustness.evaluate.evaluate_models` -- its own loader,
the same frames, corruptions and seed -- and the results are gathered on rank 0
(``torch.distributed.all_gather_object`` over gloo), put back in model order and returned to the caller. The
numbers are those of one process: every model sees the same batches either way. The ranks end with a barrier
and ``torch.distributed.destroy_process_group()`` (gloo aborts flakily at exit otherwise).

Runtime of the merged result: ``wall_s`` and ``setup_s`` of the whole launch (process start included, measured
in the caller), ``cpu_s`` the sum over the ranks (each rank's main process and loader workers),
``forward_calls`` and the per-pass model seconds summed, ``per_rank`` each rank's own figures.
"""
from __future__ import annotations

import time
from typing import Any

import pandas as pd
import torch

from bevbench.errors import BevbenchError
from bevbench.robustness.evaluate import evaluate_models


def shares(n_models: int, devices: int) -> list[list[int]]:
    """Model indices of each rank: round robin (``[0, N, 2N...]``, ``[1, N+1, ...]``...)."""
    return [list(range(r, n_models, devices)) for r in range(devices)]


def _rank_main(fabric, models, data, town, sel, kwargs: dict[str, Any], threads: int):
    """One rank: evaluate its share, gather everything on rank 0, tear the group down."""
    import torch.distributed as dist

    if threads:
        torch.set_num_threads(int(threads))
    rank, world = fabric.global_rank, fabric.world_size
    mine = [models[i] for i in shares(len(models), world)[rank]]
    result = None
    error = None
    try:
        if mine:
            result = evaluate_models(mine, data, town, sel, progress=bool(kwargs.pop("progress", False)) and rank == 0,
                                     device=fabric.device, **kwargs)
    except BevbenchError as exc:  # a user error on one rank: every rank must still reach the collectives
        error = str(exc)
    gathered: list[Any] = [None] * world
    dist.all_gather_object(gathered, (rank, result, error))
    dist.barrier()
    dist.destroy_process_group()
    return gathered if rank == 0 else None


def merge(gathered: list[tuple[int, Any, str | None]], labels: list[str]) -> tuple[pd.DataFrame, dict[str, Any], list[str], int]:
    """The ranks' ``evaluate_models`` results as one, rows in the order of ``labels``."""
    errors = [e for _, _, e in gathered if e]
    if errors:
        raise BevbenchError(errors[0])
    parts = [r for _, r, _ in sorted(gathered, key=lambda g: g[0]) if r is not None]
    rows = pd.concat([p[0] for p in parts], ignore_index=True)
    order = {label: i for i, label in enumerate(labels)}
    rows = rows.sort_values("model", key=lambda s: s.map(order), kind="stable").reset_index(drop=True)
    notes: list[str] = []
    for label in labels:  # notes name their model first ("label: ..."); the rest after
        notes += [n for p in parts for n in p[2] if n.startswith(f"{label}:")]
    notes += [n for p in parts for n in p[2] if not any(n.startswith(f"{label}:") for label in labels) and n not in notes]
    rts = [p[1] for p in parts]
    runtime = dict(rts[0])
    runtime["cpu_s"] = sum(r["cpu_s"] for r in rts)
    runtime["cpu_main_s"] = sum(r["cpu_main_s"] for r in rts)
    runtime["cpu_workers_s"] = sum(r["cpu_workers_s"] for r in rts)
    runtime["forward_calls"] = sum(r["forward_calls"] for r in rts)
    runtime["backbone_cache"] = {k: v for r in rts for k, v in r["backbone_cache"].items()}
    runtime["folded_batchnorms"] = {k: v for r in rts for k, v in r["folded_batchnorms"].items()}
    runtime["engine_setup_s"] = max(r.get("engine_setup_s", 0.0) for r in rts)
    runtime["passes"] = [dict(p, model_s=round(sum(r["passes"][i]["model_s"] for r in rts), 3)) for i, p in enumerate(rts[0]["passes"])]
    runtime["per_rank"] = [{k: r[k] for k in ("wall_s", "setup_s", "cpu_s", "forward_calls")} for r in rts]
    return rows, runtime, notes, parts[0][3]


def evaluate_parallel(models, data, town, sel, *, devices: int, threads: int = 1, accelerator: str = "cpu",
                      **kwargs) -> tuple[pd.DataFrame, dict[str, Any], list[str], int]:
    """:func:`~bevbench.robustness.runner.evaluate_models` with the models split over ``devices`` processes, CPU
    ones or one per GPU for ``accelerator`` "gpu" (module docstring); ``kwargs`` are evaluate_models' (frames,
    seed, batch_size, workers per rank, fold, precision, engine, encoder_batch, progress)."""
    from lightning.fabric import Fabric
    from lightning.fabric.strategies import DDPStrategy

    if devices < 1:
        raise BevbenchError(f"must be >= 1, got {devices}", field="--devices")
    if accelerator not in ("cpu", "gpu"):
        raise BevbenchError(f"expected cpu or gpu, got {accelerator!r}", field="--accelerator")
    devices = min(int(devices), len(models))
    t0 = time.perf_counter()
    if accelerator == "gpu":
        strategy = DDPStrategy(start_method="spawn", process_group_backend="gloo")  # the results are Python objects
        fabric = Fabric(accelerator="cuda", devices=devices, strategy=strategy)
    else:
        fabric = Fabric(accelerator="cpu", devices=devices, strategy="ddp_spawn")
    gathered = fabric.launch(_rank_main, models, data, town, sel, dict(kwargs), int(threads))
    rows, runtime, notes, n = merge(gathered, [m.label for m in models])
    wall = time.perf_counter() - t0
    runtime["setup_s"] = wall - max(r["wall_s"] - r["setup_s"] for r in runtime["per_rank"])  # process start + setup
    runtime["wall_s"] = wall
    runtime["devices"] = devices
    return rows, runtime, notes, n
