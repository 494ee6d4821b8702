"""``bevbench robustness``: load every child of a sweep once (:func:`load_models`), evaluate them all under the
corruption catalogue on one town -- in this process (:func:`bevbench.robustness.evaluate.evaluate_models`, where the
passes are described) or with the frames split over ``--devices`` processes (:mod:`bevbench.robustness.parallel`) -- and write and
log the outputs (:mod:`bevbench.robustness.outputs`).

The evaluation's names (``evaluate_models``, ``LoadedModel``, ``Pass``, ``plan``, ``probe``, ``check_precision``,
...) stay importable from here.
"""
from __future__ import annotations

import logging
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd
import torch

from bevbench.errors import BevbenchError
from bevbench.robustness import catalogue as cat
from bevbench.robustness.device import resolve_accelerator
from bevbench.robustness.engine import ENCODER_BATCH, check_encoder_batch, check_engine
from bevbench.robustness.evaluate import (  # noqa: F401  (re-exported: defined here before the split)
    CHANNEL_NAMES, PRECISIONS, LoadedModel, Pass, _model_batch, autocast, check_precision, evaluate_models, plan, probe,
)
from bevbench.robustness.parallel import evaluate_parallel

log = logging.getLogger(__name__)


@dataclass
class RobustnessResult:
    """What :func:`run_robustness` measured (``rows``: one per model, instance and camera variant)."""

    sweep: Any
    town: str
    out_dir: Path
    rows: pd.DataFrame
    frames: int
    selection: cat.Selection
    runtime: dict[str, Any]
    models: list[str]
    notes: list[str] = field(default_factory=list)
    files: list[Path] = field(default_factory=list)
    seed: int = 0
    aggregate: pd.DataFrame | None = None  # set by outputs.write_outputs: one row per model, corruption, severity
    summary: dict[str, dict[str, Any]] = field(default_factory=dict)  # per model: clean IoU, mRR, worst corruption


# ----------------------------------------------------------------------------------------------- loading
def load_models(sweep, cache_dir: Path, notes: list[str], only: list[str] | None = None) -> list[LoadedModel]:
    """Every child with a checkpoint (of the run names ``only``, when given), loaded once (eval mode), in the
    paper's model order then by seed; none at all is a :class:`BevbenchError`, an unknown name too."""
    from bevbench.data.datamodule import camera_names
    from bevbench.report import tables as T
    from bevbench.report.inference import find_checkpoint
    from bevbench.training.module import load_checkpoint

    labels = T.order_models(sweep.runs["label"])
    unknown = [m for m in (only or []) if m not in labels]
    if unknown:
        raise BevbenchError(f"models {unknown} not in the sweep; it has {', '.join(labels)}", field="--models")
    out, missing = [], []
    for label in [m for m in labels if not only or m in only]:
        runs = sweep.runs[sweep.runs["label"] == label].sort_values("seed")
        for _, run in runs.iterrows():  # every child: one per seed (named <label>-s<seed> when there are several)
            name = label if len(runs) == 1 else f"{label}-s{int(run['seed'])}"
            ckpt = find_checkpoint(sweep, run, cache_dir)
            if ckpt is None:
                missing.append(name)
                continue
            module = load_checkpoint(ckpt).eval()
            out.append(LoadedModel(name, str(run["run_id"]), module, camera_names(module.cfg.loader), float(module.threshold),
                                   channels=list(getattr(module, "channels", CHANNEL_NAMES))))
    if not out:
        raise BevbenchError(f"sweep {sweep.parent_id} has no checkpoint for any child ({', '.join(missing)}): "
                            "nothing to evaluate (artifact checkpoints/best.ckpt or best.ckpt in the run folder)", field="--sweep")
    if missing:
        notes.append(f"no checkpoint for {', '.join(missing)}: left out")
    sizes = {(int(m.module.cfg.loader.image_height), int(m.module.cfg.loader.image_width)) for m in out}
    if len(sizes) > 1:
        raise BevbenchError(f"the children load images at different sizes {sorted(sizes)}; evaluate them separately", field="--sweep")
    return out



def run_robustness(
    town: str,
    *,
    sweep_id: str | None = None,
    selection: cat.Selection | None = None,
    frames: int = 0,
    out: str | Path | None = None,
    data_dir: str | Path | None = None,
    tracking_uri: str | None = None,
    seed: int = 0,
    batch_size: int = 8,
    workers: int = 2,
    threads: int = 0,
    log_to_mlflow: bool = True,
    progress: bool = False,
    fold: bool = True,
    precision: str = "32-true",
    devices: int = 1,
    engine: str = "torch",
    encoder_batch: int | None = None,
    accelerator: str = "auto",
    models: list[str] | None = None,
) -> RobustnessResult:
    """Evaluate every child of a sweep (default: the latest) on ``town`` under ``selection``; write the outputs
    (:mod:`bevbench.robustness.outputs`) into ``out`` (default ``reports/<sweep id>/<town>/``) and, unless
    ``log_to_mlflow`` is False, log ``{town}-robust/...`` metrics on each child and the files on the parent.
    ``threads`` > 0 sets torch's intra-op threads of this process (0: leave torch's default). ``fold``,
    ``precision``, ``engine``, ``encoder_batch`` and ``devices`` are the speed options (module docstring);
    ``accelerator`` auto | cpu | gpu where the forwards run (:mod:`bevbench.robustness.device`; ``devices`` then
    counts GPUs); ``encoder_batch`` None: :data:`~bevbench.robustness.engine.ENCODER_BATCH` images per encoder call
    on the CPU, the whole batch (0) on a GPU. ``models``: only these children (run names; default all)."""
    from bevbench.report.build import find_data_dir
    from bevbench.report.data import load_sweep
    from bevbench.robustness import outputs
    from bevbench.training.evaluation import routes_for

    sel = selection or cat.make_selection()
    precision = check_precision(precision)
    engine = check_engine(engine)
    if devices < 1:
        raise BevbenchError(f"must be >= 1, got {devices}", field="--devices")
    accelerator = resolve_accelerator(accelerator, devices=devices, engine=engine)
    encoder_batch = check_encoder_batch((ENCODER_BATCH if accelerator == "cpu" else 0) if encoder_batch is None else encoder_batch)
    if engine != "torch":
        from bevbench.robustness.engine import require_openvino

        require_openvino()  # not installed: the one-line error before the sweep is loaded
    if threads < 0:
        raise BevbenchError(f"must be >= 0, got {threads}", field="--threads")
    if threads:
        torch.set_num_threads(int(threads))
    t0, c0 = time.perf_counter(), time.process_time()
    sweep = load_sweep(sweep_id, tracking_uri)
    data = find_data_dir(sweep, data_dir)
    if data is None:
        raise BevbenchError("no dataset folder given or recorded on the sweep", field="--data")
    routes_for(data, town)  # an unknown town fails before the models are loaded
    notes: list[str] = []
    with tempfile.TemporaryDirectory(prefix="bevbench-robust-") as tmp:  # checkpoints: loaded into memory, then removed
        models = load_models(sweep, Path(tmp), notes, only=models)
    load_s, load_cpu = time.perf_counter() - t0, time.process_time() - c0
    kwargs = dict(frames=frames, seed=seed, batch_size=batch_size, progress=progress, fold=fold, precision=precision, engine=engine,
                  encoder_batch=encoder_batch)
    if devices > 1:
        rows, runtime, more, n = evaluate_parallel(models, data, town, sel, devices=devices, threads=threads, accelerator=accelerator,
                                                   workers=-(-int(workers) // int(devices)), **kwargs)
    else:
        rows, runtime, more, n = evaluate_models(models, data, town, sel, workers=workers,
                                                 device="cuda" if accelerator == "gpu" else "cpu", **kwargs)
    runtime["load_s"] = load_s
    runtime["wall_s"] += load_s
    runtime["cpu_s"] += load_cpu
    runtime["cpu_main_s"] += load_cpu
    out_dir = Path(out) if out else Path("reports") / sweep.parent_id / town
    result = RobustnessResult(sweep, town, out_dir, rows, n, sel, runtime, [m.label for m in models], notes + more, seed=int(seed))
    outputs.write_outputs(result)
    if log_to_mlflow:
        outputs.log_to_mlflow(result)
    return result
