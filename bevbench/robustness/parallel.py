"""``--devices N``: the frames of a robustness run split over N processes (Lightning Fabric, ``ddp_spawn``): N CPU
processes under ``--accelerator cpu``, one process per GPU under ``--accelerator gpu`` (each rank's forwards on its
own device, ``fabric.device``; the collectives over gloo either way, since they only carry counts and results).

Every rank holds every model and builds the same list of batches (pass by pass, ``--batch-size`` frames each),
evaluating its share of every pass (:func:`bevbench.robustness.evaluate.share`, the ``shard`` of
:func:`~bevbench.robustness.evaluate.evaluate_models`: each pass split evenly to one batch) with its own loader: each corrupted batch is decoded and corrupted once in the whole run, and the ranks share the work
of every pass and model evenly whatever the models (the clean pass, with its cached-feature instances, costs
as much as a dozen image passes). Each (model, instance) metric's true-positive, false-positive and
false-negative counts are then summed over the ranks (one ``all_reduce`` of a flat int64 tensor, ``reduce``):
the IoUs are those of one process to the bit, since every model sees the same batches either way. Rank 0's
result is returned to the caller with the ranks' runtimes merged; the ranks end with a barrier and
``torch.distributed.destroy_process_group()`` (gloo aborts flakily at exit otherwise). An error on one rank
(a corrupt file in its share of the frames) reaches the others at the reduce, so every rank stops with it.

Before, the ranks split the models (round robin) and each one decoded and corrupted every frame for its own
models: the loader work was done N times, and four busy processes (two ranks, two loader workers) shared the
two cores (docs/robustness.md, Speed).

Runtime of the merged result: ``wall_s`` and ``setup_s`` of the whole launch (process start included, measured
in the caller), ``cpu_s`` the sum over the ranks (each rank's main process and loader workers),
``forward_calls``, the backbone and attention caches' hits and misses and the per-pass model seconds summed, ``per_rank``
each rank's own figures.
"""
from __future__ import annotations

import time
from typing import Any

import pandas as pd
import torch

from bevbench.errors import BevbenchError
from bevbench.robustness.evaluate import evaluate_models


class _FailedElsewhere(BevbenchError):
    """Another rank's exception, raised on this one at the reduce (the caller reports that rank's own error)."""


def _sync(counts: torch.Tensor, error: BaseException | None) -> torch.Tensor:
    """``reduce`` of :func:`~bevbench.robustness.evaluate.evaluate_models` under torch.distributed: every rank's
    error message first (all_gather_object), raised on every rank when any is set (this rank's own exception on
    the rank that had it); else the sum of ``counts`` over the ranks (all_reduce over gloo, on the CPU)."""
    import torch.distributed as dist

    errors: list[Any] = [None] * dist.get_world_size()
    dist.all_gather_object(errors, None if error is None else f"{type(error).__name__}: {error}")
    if error is not None:
        raise error
    for rank, message in enumerate(errors):
        if message is not None:
            raise _FailedElsewhere(f"rank {rank} failed: {message}")
    total = counts.detach().to("cpu", torch.int64).clone()
    dist.all_reduce(total, op=dist.ReduceOp.SUM)
    return total


def _rank_main(fabric, models, data, town, sel, kwargs: dict[str, Any], threads: int):
    """One rank: evaluate its share of the batches, sum the counts, gather the runtimes on rank 0, tear down."""
    import torch.distributed as dist

    if threads:
        torch.set_num_threads(int(threads))
    rank, world = fabric.global_rank, fabric.world_size
    result = None
    error = None
    own = True  # False: the error was another rank's, raised here at the reduce
    try:
        result = evaluate_models(models, data, town, sel, progress=bool(kwargs.pop("progress", False)) and rank == 0,
                                 device=fabric.device, shard=(rank, world), reduce=_sync, **kwargs)
    except _FailedElsewhere as exc:  # the failing rank reports its own error; this one's says where it came from
        error, own = str(exc), False
    except BevbenchError as exc:  # a user error: raised on every rank (setup is the same; the loop's at _sync)
        error = str(exc)
    if result is not None and rank:
        result = (None, result[1], None, None)  # rank 0's rows already hold every rank's counts: the runtime only
    gathered: list[Any] = [None] * world
    dist.all_gather_object(gathered, (rank, result, error, own))
    dist.barrier()
    dist.destroy_process_group()
    return gathered if rank == 0 else None


def merge(gathered: list[tuple[int, Any, str | None, bool]]) -> tuple[pd.DataFrame, dict[str, Any], list[str], int]:
    """Rank 0's ``evaluate_models`` result (its rows hold the counts of every rank) with the ranks' runtimes
    merged (module docstring); an error as a :class:`BevbenchError`: the first rank's own one, else the first
    "rank r failed" (a rank whose own exception was not a user error)."""
    ranked = sorted(gathered, key=lambda g: g[0])
    errors = [e for _, _, e, own in ranked if e and own] + [e for _, _, e, own in ranked if e and not own]
    if errors:
        raise BevbenchError(errors[0])
    parts = [r for _, r, _, _ in ranked]
    rows, first, notes, n = parts[0]
    rts = [p[1] for p in parts]
    runtime = dict(first)
    for key in ("cpu_s", "cpu_main_s", "cpu_workers_s", "forward_calls"):
        runtime[key] = sum(r[key] for r in rts)
    for cache in ("backbone_cache", "attention_cache"):
        runtime[cache] = {label: {k: sum(r[cache][label][k] for r in rts) for k in ("hits", "misses")} for label in first[cache]}
    runtime["engine_setup_s"] = max(r.get("engine_setup_s", 0.0) for r in rts)
    runtime["passes"] = [dict(p, model_s=round(sum(r["passes"][i]["model_s"] for r in rts), 3)) for i, p in enumerate(first["passes"])]
    runtime["per_rank"] = [{k: r[k] for k in ("wall_s", "setup_s", "cpu_s", "forward_calls")} for r in rts]
    return rows, runtime, notes, n


def evaluate_parallel(models, data, town, sel, *, devices: int, threads: int = 1, accelerator: str = "cpu",
                      **kwargs) -> tuple[pd.DataFrame, dict[str, Any], list[str], int]:
    """:func:`~bevbench.robustness.runner.evaluate_models` with the batches split over ``devices`` processes, CPU
    ones or one per GPU for ``accelerator`` "gpu" (module docstring); ``kwargs`` are evaluate_models' (frames,
    seed, batch_size, workers per rank, fold, precision, engine, encoder_batch, progress)."""
    from lightning.fabric import Fabric
    from lightning.fabric.strategies import DDPStrategy

    if devices < 1:
        raise BevbenchError(f"must be >= 1, got {devices}", field="--devices")
    if accelerator not in ("cpu", "gpu"):
        raise BevbenchError(f"expected cpu or gpu, got {accelerator!r}", field="--accelerator")
    devices = int(devices)
    t0 = time.perf_counter()
    if accelerator == "gpu":
        strategy = DDPStrategy(start_method="spawn", process_group_backend="gloo")  # the results are Python objects
        fabric = Fabric(accelerator="cuda", devices=devices, strategy=strategy)
    else:
        fabric = Fabric(accelerator="cpu", devices=devices, strategy="ddp_spawn")
    gathered = fabric.launch(_rank_main, models, data, town, sel, dict(kwargs), int(threads))
    rows, runtime, notes, n = merge(gathered)
    wall = time.perf_counter() - t0
    runtime["setup_s"] = wall - max(r["wall_s"] - r["setup_s"] for r in runtime["per_rank"])  # process start + setup
    runtime["wall_s"] = wall
    runtime["devices"] = devices
    return rows, runtime, notes, n
