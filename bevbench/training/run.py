"""Library entry points: :func:`train` one model (the run's lifecycle, here) and :func:`evaluate` a trained run on
any routes (:mod:`bevbench.training.evaluation`, re-exported here with the other names this module had before it
was split: the run folder's names and the checks in :mod:`bevbench.training.setup`, the DDP attach of a rank > 0
to rank 0's ``run.json`` in :mod:`bevbench.training.distributed`).

A training run has a deterministic folder ``<train.runs_dir>/<run name>/`` holding::

    run.json     run id, tracking URI, experiment, run name (written as soon as the MLflow run exists)
    config.json  the full resolved config
    best.ckpt    lowest val/loss so far          last.ckpt    end of the latest epoch
    eval/<split>/per_frame.parquet, summary.json, iou_vs_threshold.csv   of each evaluate()
    eval/threshold_selection.json   the per-channel thresholds selected on the validation routes (once)

``resume=True`` continues from ``last.ckpt`` under the same MLflow run id (from ``run.json``). The datasets are
built (every file stat'ed, the first frame decoded) before the MLflow run or the folder exist, so bad input
leaves nothing behind; a run that failed later but before its first checkpoint (status FAILED, no ``*.ckpt``)
does not block the same command: its folder is cleared and its MLflow run deleted (MLflow's trash keeps it).
Each run logs its dataset as an MLflow dataset input (:func:`bevbench.training.tracking.log_dataset`).
"""
from __future__ import annotations

import datetime
import json
import logging
import time
from pathlib import Path
from typing import Any

from bevbench.config import Config
from bevbench.data import format as fmt
from bevbench.errors import BevbenchError
from bevbench.training.distributed import (  # noqa: F401  (RUN_FILE_*: re-exported)
    RUN_FILE_SLACK_S, RUN_FILE_WAIT_S, attach_run_file, end_process_group, global_rank,
)
from bevbench.training.evaluation import (  # noqa: F401  (re-exported: defined here before the split)
    BLIND_CURVE_FILE, BLIND_PER_FRAME_FILE, CURVE_FILE, PER_FRAME_FILE, SELECTION_FILE, SUMMARY_FILE, THRESHOLD_PARAMS, evaluate, routes_for, threshold_params,
)
from bevbench.training.setup import (  # noqa: F401  (re-exported: defined here before the split)
    BEST, LAST, PRECISIONS, RUN_FILE, _devices, default_run_name, run_tags, seed, validate_names, validate_precision,
    weights_record, with_normalisation,
)

log = logging.getLogger(__name__)

#: Config keys that may differ between a run and its resume (hardware and tracking only).
RESUME_FREE_KEYS = ("train.accelerator", "train.devices", "train.num_nodes", "train.strategy", "train.tracking_uri", "loader.workers")


def _config_diff(a: Config, b: Config) -> list[str]:
    fa, fb = a.flat(), b.flat()
    return sorted(k for k in set(fa) | set(fb) if k not in RESUME_FREE_KEYS and fa.get(k) != fb.get(k))


def _final_metrics(trainer) -> dict[str, float]:
    out = {}
    for key, value in trainer.callback_metrics.items():
        try:
            out[key] = float(value)
        except (TypeError, ValueError):
            continue
    return dict(sorted(out.items()))


def train(
    cfg: Config,
    data_dir: str | Path,
    *,
    run_name: str | None = None,
    parent_run_id: str | None = None,
    resume: bool = False,
    tags: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Train ``cfg.model`` on ``cfg.loader.train``, validating on ``cfg.loader.val``, tracked in MLflow.

    Args:
        cfg: the full resolved config (``config.resolve``).
        data_dir: dataset folder (format v1).
        run_name: run (and folder) name; default :func:`default_run_name`.
        parent_run_id: MLflow run to nest this one under (a sweep's parent run).
        resume: continue the run in ``<runs_dir>/<run name>/`` from ``last.ckpt`` under the same MLflow run.
        tags: extra MLflow tags.

    Returns:
        ``{"run_id", "run_name", "run_dir", "experiment_id", "tracking_uri", "best_checkpoint", "last_checkpoint",
        "metrics": {name: float} (last logged values, e.g. "val/iou_road"), "steps", "epochs", "train_seconds"}``.
    """
    import lightning as L
    from lightning.pytorch.callbacks import EarlyStopping, LearningRateMonitor, ModelCheckpoint, RichProgressBar

    from bevbench.data.datamodule import BevDataModule, camera_names
    from bevbench.training import tracking
    from bevbench.training.callbacks import CheckpointArtifacts, OneCycleControl, PredictionFigures
    from bevbench.training.module import BevModule

    validate_names(cfg)
    cfg = with_normalisation(cfg)  # the image normalisation follows the backbone's weights; logged with the config
    precision = validate_precision(cfg)
    data_dir = Path(data_dir)
    if not (data_dir / fmt.MANIFEST).is_file():
        raise BevbenchError("not a bevbench dataset (no dataset.json)", path=data_dir, field="--data")
    t = cfg.train
    run_name = run_name or default_run_name(cfg)
    run_dir = (Path(t.runs_dir) / run_name).resolve()
    run_file = run_dir / RUN_FILE
    last = run_dir / LAST
    ckpt_path = None
    rank = global_rank()  # Lightning re-runs the command for the other DDP ranks: only rank 0 creates or writes
    if resume:
        if not run_file.is_file():
            raise BevbenchError(f"nothing to resume: no {RUN_FILE} (train it first without --resume)", path=run_dir, field="--resume")
        state = json.loads(run_file.read_text())
        saved = Config.from_dict(json.loads((run_dir / "config.json").read_text()))
        diff = _config_diff(saved, cfg)
        if diff:
            raise BevbenchError(f"config differs from the run being resumed at {', '.join(diff)}", path=run_dir / "config.json", field=diff[0])
        tracking_uri = tracking.resolve_tracking_uri(t.tracking_uri or state.get("tracking_uri"))
        run_id = state["run_id"]
        ckpt_path = str(last) if last.is_file() else None
    elif rank > 0:
        # a DDP worker process re-running the launcher's command: attach to the run rank 0 creates (never create)
        state = attach_run_file(run_file)
        tracking_uri, run_id = state["tracking_uri"], state["run_id"]
    else:
        tracking_uri = tracking.resolve_tracking_uri(t.tracking_uri)
        run_id = None
        if run_file.is_file():  # only a run that failed before its first checkpoint is cleared; else an error
            _clear_failed_attempt(run_dir, tracking_uri)

    seed(cfg)
    datamodule = BevDataModule(cfg, data_dir)
    # bad input (missing, empty, changed or undecodable first files, wrong sizes) fails here, before any run exists
    frames = {"train": len(datamodule.split_dataset(cfg.loader.train, train=True, field="loader.train")),
              "val": len(datamodule.split_dataset(cfg.loader.val, field="loader.val"))}
    module = BevModule(cfg.to_dict())
    all_tags = run_tags(cfg, tags)
    if parent_run_id:
        all_tags["mlflow.parentRunId"] = parent_run_id
    logger = tracking.make_logger(tracking_uri, t.experiment, run_name, tags=all_tags, run_id=run_id)
    mlflow_client = logger.experiment  # a no-op stand-in on ranks > 0 (Lightning's rank_zero_experiment)
    if run_id is None:
        run_id = logger.run_id
        run_dir.mkdir(parents=True, exist_ok=True)
        fmt.atomic_write_text(run_dir / "config.json", cfg.to_json())
        fmt.atomic_write_json(run_file, {"run_id": run_id, "run_name": run_name, "tracking_uri": tracking_uri, "experiment": t.experiment})
        tracking.log_config(mlflow_client, run_id, cfg)
        mlflow_client.set_tag(run_id, "run_dir", str(run_dir))
        weights = weights_record(module.net)
        if weights:  # which backbone weights the run started from (params, and one readable tag)
            from mlflow.entities import Param

            mlflow_client.log_batch(run_id, params=[Param(k, v) for k, v in weights.items()])
            sha = weights["weights.sha256"]
            mlflow_client.set_tag(run_id, "weights", f"{weights['weights.backbone']} {weights['weights.source']}".strip()
                                  + (f" sha256:{sha[:16]}" if sha else ""))
    elif rank == 0:
        mlflow_client.update_run(run_id, status="RUNNING")
        mlflow_client.set_tag(run_id, "resumed_from", ckpt_path or "scratch")
    if rank == 0:
        tracking.log_dataset(mlflow_client, run_id, data_dir, frames, {"train": cfg.loader.train, "val": cfg.loader.val})

    cams = camera_names(cfg.loader)
    callbacks = [
        ModelCheckpoint(dirpath=run_dir, filename="best", monitor="val/loss", mode="min", save_top_k=1, enable_version_counter=False),
        # last.ckpt: its own unmonitored checkpoint, written at every validation (epoch end). Lightning 2.6's
        # save_last=True writes last.ckpt only when the monitored checkpoint was saved at that step, i.e. when
        # val/loss improved: after an epoch that did not improve, last.ckpt (the resume point) lagged behind.
        ModelCheckpoint(dirpath=run_dir, filename="last", save_top_k=1, enable_version_counter=False),
        LearningRateMonitor(logging_interval="step"),
        RichProgressBar(),
        CheckpointArtifacts(run_dir),
    ]
    if t.log_images:
        callbacks.append(PredictionFigures(t.figure_frames, cams.index("front") if "front" in cams else 0))
    val_batches = -(-frames["val"] // int(cfg.loader.batch_size))
    callbacks.append(OneCycleControl(t.max_time_min * 60.0 if t.max_time_min > 0 else None, val_batches=val_batches))
    if t.early_stopping > 0:
        callbacks.append(EarlyStopping(monitor="val/loss", mode="min", patience=int(t.early_stopping)))
    trainer = L.Trainer(
        max_epochs=int(t.epochs),
        max_steps=int(t.max_steps),
        max_time=datetime.timedelta(minutes=float(t.max_time_min)) if t.max_time_min > 0 else None,
        gradient_clip_val=float(t.grad_clip) if t.grad_clip > 0 else None,
        accelerator=t.accelerator,
        devices=_devices(t.devices),
        num_nodes=int(t.num_nodes),
        strategy=t.strategy,
        precision=precision,
        deterministic="warn" if t.deterministic else None,
        check_val_every_n_epoch=int(t.val_every),
        log_every_n_steps=int(t.log_every_n_steps),
        num_sanity_val_steps=0,
        logger=logger,
        callbacks=callbacks,
        default_root_dir=str(run_dir),
        enable_model_summary=False,
    )
    t0 = time.perf_counter()
    status = "FAILED"
    try:
        trainer.fit(module, datamodule=datamodule, ckpt_path=ckpt_path)
        status = "FINISHED"
    finally:
        if trainer.is_global_zero and status == "FAILED":
            mlflow_client.set_terminated(run_id, "FAILED")
    seconds = time.perf_counter() - t0
    # DDP: tear the group down on every rank, so rank 0 evaluates on one device and a sweep's next fit regroups
    end_process_group()
    if rank == 0:
        mlflow_client.log_metric(run_id, "train_seconds", seconds, step=trainer.global_step)
    return {
        "run_id": run_id,
        "run_name": run_name,
        "run_dir": str(run_dir),
        "experiment_id": logger.experiment_id,
        "tracking_uri": tracking_uri,
        "best_checkpoint": str(run_dir / BEST) if (run_dir / BEST).is_file() else None,
        "last_checkpoint": str(last) if last.is_file() else None,
        "metrics": _final_metrics(trainer),
        "steps": int(trainer.global_step),
        "epochs": int(trainer.current_epoch),
        "train_seconds": seconds,
    }


def _clear_failed_attempt(run_dir: Path, tracking_uri: str) -> None:
    """The run folder holds a ``run.json``: clear it when its run FAILED before any checkpoint (e.g. on bad input,
    since fixed), deleting that MLflow run; anything else (a checkpoint, a run still RUNNING or KILLED) is an
    error: ``--resume`` continues it, or pick another name."""
    from bevbench.training import tracking

    state = json.loads((run_dir / RUN_FILE).read_text())
    old = state.get("run_id")
    status = None
    if not any(run_dir.glob("*.ckpt")):
        try:
            status = tracking.client(state.get("tracking_uri") or tracking_uri).get_run(old).info.status
        except Exception:  # noqa: BLE001 (another store, a deleted run: not ours to clear)
            status = None
    if status != "FAILED":
        raise BevbenchError(f"run folder already holds run {old}; pass --resume to continue it, or remove the folder / pick another run name",
                            path=run_dir, field="run name")
    tracking.client(state.get("tracking_uri") or tracking_uri).delete_run(old)
    for name in (RUN_FILE, "config.json"):
        (run_dir / name).unlink(missing_ok=True)
    log.warning("%s: run %s failed before its first checkpoint; deleted (MLflow's trash keeps it), starting afresh", run_dir, old)
