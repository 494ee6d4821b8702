"""Library entry points: :func:`train` one model and :func:`evaluate` a trained run on any routes.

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
import tempfile
import time
from pathlib import Path
from typing import Any

from bevbench.config import CAMERA_LAYOUTS, Config, parse_route_list
from bevbench.data import format as fmt
from bevbench.errors import BevbenchError, unknown_name

log = logging.getLogger(__name__)

RUN_FILE = "run.json"
#: Evaluation outputs, locally ``<run dir>/eval/<split>/`` and as the run's artifacts ``eval/<split>/``.
PER_FRAME_FILE, SUMMARY_FILE = "per_frame.parquet", "summary.json"
#: Per split: dataset-level IoU at each ``train.threshold_grid`` value (columns threshold, road, lane, route).
CURVE_FILE = "iou_vs_threshold.csv"
#: Once per run, ``eval/threshold_selection.json``: the thresholds selected on the validation routes, and why.
SELECTION_FILE = "threshold_selection.json"
#: Params of the validation-selected thresholds of the study's channels, in order (:func:`threshold_params`).
THRESHOLD_PARAMS = tuple(f"eval.threshold_{c}" for c in fmt.CHANNELS)


def threshold_params(channels) -> tuple[str, ...]:
    """Params of the validation-selected thresholds of ``channels`` (``eval.threshold_<channel>``), in order."""
    return tuple(f"eval.threshold_{c}" for c in channels)
BEST, LAST = "best.ckpt", "last.ckpt"
#: Config keys that may differ between a run and its resume (hardware and tracking only).
RESUME_FREE_KEYS = ("train.accelerator", "train.devices", "train.num_nodes", "train.strategy", "train.tracking_uri", "loader.workers")
#: ``train.precision`` values passed to Lightning's Trainer (docs/sweep.md: which GPU takes which).
PRECISIONS = ("32-true", "bf16-mixed", "16-mixed", "bf16-true", "16-true", "64-true")
#: How much older than this process a ``run.json`` may be for a DDP rank > 0 to attach to it (seconds).
RUN_FILE_SLACK_S = 120.0
#: How long a DDP rank > 0 waits for rank 0's ``run.json`` (in a sweep rank 0 first evaluates the previous child).
RUN_FILE_WAIT_S = 3600.0
_STARTED = time.time()


def default_run_name(cfg: Config) -> str:
    """``{model}-{loss}-{n}cam``, plus ``-s{seed}`` when the seed is not 0 (so seeds get their own folders)."""
    from bevbench.training.module import n_cameras

    name = f"{cfg.model.name}-{cfg.train.loss}-{n_cameras(cfg)}cam"
    return name if int(cfg.train.seed) == 0 else f"{name}-s{int(cfg.train.seed)}"


def validate_names(cfg: Config) -> None:
    """Model, loss and camera layout must be known names (one-line :class:`BevbenchError` listing valid ones)."""
    from bevbench.models import MODELS
    from bevbench.training.losses import LOSSES

    if cfg.model.name not in MODELS:
        raise unknown_name("model", cfg.model.name, MODELS)
    if cfg.train.loss not in LOSSES:
        raise unknown_name("loss", cfg.train.loss, LOSSES)
    if not cfg.loader.camera_names and cfg.loader.cameras not in CAMERA_LAYOUTS:
        raise unknown_name("cameras", str(cfg.loader.cameras), [str(k) for k in CAMERA_LAYOUTS])


def run_tags(cfg: Config, extra: dict[str, Any] | None = None) -> dict[str, str]:
    """MLflow tags of a training run: model, loss, cameras, seed, preset, bev_channels (+ ``extra``)."""
    from bevbench.training.module import n_cameras

    tags = {"model": cfg.model.name, "loss": cfg.train.loss, "cameras": str(n_cameras(cfg)), "seed": str(cfg.train.seed), "preset": cfg.preset}
    tags["bev_channels"] = ",".join(cfg.bev.channels)
    tags.update({str(k): str(v) for k, v in (extra or {}).items()})
    return tags


def _devices(value: str | int) -> str | int | list[int]:
    text = str(value).strip()
    if text.lstrip("-").isdigit():
        return int(text)
    if "," in text:
        try:
            return [int(v) for v in text.split(",") if v.strip()]
        except ValueError as exc:
            raise BevbenchError(f"bad device list {text!r}", field="train.devices") from exc
    return text


def validate_precision(cfg: Config) -> str:
    """``train.precision`` checked against :data:`PRECISIONS` and the accelerator (fp16 AMP needs a GPU)."""
    precision = str(cfg.train.precision).strip()
    if precision not in PRECISIONS:
        raise BevbenchError(f"unknown precision {precision!r}; valid: {', '.join(PRECISIONS)}", field="train.precision")
    if precision.startswith("16") and str(cfg.train.accelerator).strip() == "cpu":
        raise BevbenchError(f"{precision} (float16) needs a GPU; on CPU use bf16-mixed or 32-true", field="train.precision")
    return precision


def _attach_run_file(run_file: Path) -> dict:
    """DDP rank > 0: wait (bounded) for the ``run.json`` rank 0 writes when it creates the run, and read it."""
    from bevbench.training.distributed import wait_for_file

    fresh = lambda p: p.stat().st_mtime >= _STARTED - RUN_FILE_SLACK_S  # noqa: E731 (not a stale one)
    wait_for_file(run_file, fresh, timeout_s=RUN_FILE_WAIT_S, what="run.json", field="run name")
    return json.loads(run_file.read_text())


def _seed(cfg: Config) -> None:
    import lightning as L
    import torch

    L.seed_everything(int(cfg.train.seed), workers=True, verbose=False)
    if cfg.train.deterministic:
        torch.use_deterministic_algorithms(True, warn_only=True)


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
    from bevbench.training.distributed import end_process_group, global_rank
    from bevbench.training.callbacks import CheckpointArtifacts, OneCycleControl, PredictionFigures
    from bevbench.training.module import BevModule

    validate_names(cfg)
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
        state = _attach_run_file(run_file)
        tracking_uri, run_id = state["tracking_uri"], state["run_id"]
    else:
        tracking_uri = tracking.resolve_tracking_uri(t.tracking_uri)
        run_id = None
        if run_file.is_file():  # only a run that failed before its first checkpoint is cleared; else an error
            _clear_failed_attempt(run_dir, tracking_uri)

    _seed(cfg)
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
    elif rank == 0:
        mlflow_client.update_run(run_id, status="RUNNING")
        mlflow_client.set_tag(run_id, "resumed_from", ckpt_path or "scratch")
    if rank == 0:
        tracking.log_dataset(mlflow_client, run_id, data_dir, frames, {"train": cfg.loader.train, "val": cfg.loader.val})

    cams = camera_names(cfg.loader)
    callbacks = [
        ModelCheckpoint(dirpath=run_dir, filename="best", monitor="val/loss", mode="min", save_top_k=1, save_last=True, enable_version_counter=False),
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


def routes_for(data_dir: str | Path, spec_or_town: str) -> str:
    """A ``town:route`` list: ``spec_or_town`` itself if it has ``:``, else every route of that town in the dataset."""
    spec_or_town = spec_or_town.strip()
    if ":" in spec_or_town:
        return spec_or_town
    routes = fmt.list_routes(data_dir)
    towns = sorted({t for t, _ in routes})
    ids = [r for t, r in routes if t == spec_or_town]
    if not ids:
        raise unknown_name("town", spec_or_town, towns or ["(dataset has no routes)"], path=data_dir)
    return f"{spec_or_town}:" + ",".join(f"{r:02d}" for r in ids)


def evaluate(
    run_id: str,
    data_dir: str | Path,
    spec_or_town: str,
    *,
    tracking_uri: str | None = None,
    split_name: str | None = None,
) -> dict[str, Any]:
    """Evaluate a training run's best checkpoint on a town (all its routes) or a ``town:route`` list.

    Loads the run's logged ``config.json`` and ``best.ckpt`` (from the run folder when present, else the
    ``checkpoints/`` artifact; ``torch.load(weights_only=True)``), runs the test loop, and writes to the run:
    metrics ``{split}/iou_road|iou_lane|iou_route|loss`` (and ``iou_vehicle`` / ``iou_pedestrian`` when the run's
    ``bev.channels`` has them; dataset level at ``train.threshold``), the per-frame IoU
    table ``eval/<split>/per_frame.parquet`` (FRAME_COLUMNS; NaN = empty-vs-empty) and ``eval/<split>/summary.json``.

    Validation-selected thresholds: the dataset-level IoU at every ``train.threshold_grid`` value is written as
    ``eval/<split>/iou_vs_threshold.csv`` (``threshold,road,lane,route`` and one column per further channel of
    the run's ``bev.channels``) and the metrics
    ``{split}/iou_<channel>_valthr`` are the IoU at each channel's threshold selected on the run's validation
    routes (``loader.val``) only. The selection is made once per run, the first time the run is evaluated on any
    split (with an extra pass over the validation routes unless the split is them), logged as params
    ``eval.threshold_road|lane|route`` plus ``eval/threshold_selection.json``, and read back from those params by
    every later evaluation, so re-evaluating never re-selects.

    Args:
        split_name: metric prefix and file suffix; default ``"test"``.

    Returns:
        ``{"run_id", "split", "routes", "frames", "metrics": {...}, "summary": {...}, "parquet", "summary_path",
        "thresholds": {channel: selected threshold}, "curve_csv"}``.
    """
    from bevbench.training import tracking
    from bevbench.training.metrics import curve_frame
    from bevbench.training.module import load_checkpoint

    split = (split_name or "test").strip()
    if not split or any(ch in split for ch in "/\\ "):
        raise BevbenchError(f"bad split name {split!r} (no spaces or slashes)", field="split_name")
    tracking_uri = tracking.resolve_tracking_uri(tracking_uri)
    mlflow_client = tracking.client(tracking_uri)
    run = tracking.get_run(mlflow_client, run_id, tracking_uri)
    cfg = tracking.load_run_config(mlflow_client, run_id)
    data_dir = Path(data_dir)
    if not (data_dir / fmt.MANIFEST).is_file():
        raise BevbenchError("not a bevbench dataset (no dataset.json)", path=data_dir, field="--data")
    spec = routes_for(data_dir, spec_or_town)

    run_dir = Path(run.data.tags.get("run_dir") or Path(cfg.train.runs_dir).resolve() / run.info.run_name)
    with tempfile.TemporaryDirectory() as tmp:
        best = run_dir / BEST
        if not best.is_file():
            best = tracking.download_artifact(mlflow_client, run_id, f"checkpoints/{BEST}", tmp)
        module = load_checkpoint(best)
    grid = [float(v) for v in cfg.train.threshold_grid]
    channels = list(cfg.bev.channels)
    thresholds = _logged_thresholds(run, channels)  # selected by an earlier evaluation of this run: never re-selected
    available: dict[str, list[int]] = {}
    for town, rid in fmt.list_routes(data_dir):
        available.setdefault(town, []).append(rid)
    is_val = set(parse_route_list(spec, available)) == set(parse_route_list(cfg.loader.val, available, field="loader.val"))
    if thresholds is None and not is_val:  # select on the validation routes first, whatever split comes first
        _test_pass(module, cfg, data_dir, cfg.loader.val, "val", run_dir, field="loader.val (threshold selection)")
        thresholds = _select_and_log(mlflow_client, run_id, cfg, module.threshold_curve, run_dir)
    metrics = _test_pass(module, cfg, data_dir, spec, split, run_dir)
    curve = module.threshold_curve.numpy()  # [T,C] dataset-level IoU at each grid threshold
    if thresholds is None:  # this split is the validation routes: select on this very pass
        thresholds = _select_and_log(mlflow_client, run_id, cfg, curve, run_dir)
    for c, (name, thr) in enumerate(zip(channels, thresholds)):
        metrics[f"{split}/iou_{name}_valthr"] = float(curve[_grid_index(grid, thr), c])
    df = module.frame_table.frame()
    from bevbench.training.metrics import summarise_frames

    selected = dict(zip(channels, thresholds))
    summary = {"run_id": run_id, "split": split, "routes": spec, "checkpoint": str(best), "metrics": metrics,
               "thresholds_valthr": selected, "threshold_routes": cfg.loader.val, **summarise_frames(df)}

    out_dir = run_dir / "eval" / split
    out_dir.mkdir(parents=True, exist_ok=True)
    parquet = out_dir / PER_FRAME_FILE
    tmp_parquet = out_dir / f".{PER_FRAME_FILE}.tmp"
    df.to_parquet(tmp_parquet, index=False)
    tmp_parquet.replace(parquet)
    summary_path = out_dir / SUMMARY_FILE
    fmt.atomic_write_json(summary_path, summary)
    curve_csv = out_dir / CURVE_FILE
    fmt.atomic_write_text(curve_csv, curve_frame(curve, grid, channels).to_csv(index=False))

    from mlflow.entities import Metric

    now = int(time.time() * 1000)
    mlflow_client.log_batch(run_id, metrics=[Metric(k, v, now, 0) for k, v in metrics.items()])
    for path in (parquet, summary_path, curve_csv):
        mlflow_client.log_artifact(run_id, str(path), f"eval/{split}")
    mlflow_client.set_tag(run_id, f"eval.{split}.routes", spec)
    return {
        "run_id": run_id,
        "split": split,
        "routes": spec,
        "frames": int(len(df)),
        "metrics": metrics,
        "summary": summary,
        "parquet": str(parquet),
        "summary_path": str(summary_path),
        "thresholds": selected,
        "curve_csv": str(curve_csv),
    }


def _test_pass(module, cfg: Config, data_dir: Path, spec: str, split: str, run_dir: Path, field: str = "routes") -> dict[str, float]:
    """One test loop of ``module`` over the routes ``spec`` with metric prefix ``split``: the ``{split}/...``
    metrics; ``module.frame_table`` and ``module.threshold_curve`` hold the per-frame rows and the IoU curve."""
    import lightning as L

    from bevbench.data.datamodule import BevDataModule

    module.eval_split = split
    _seed(cfg)
    loader = BevDataModule(cfg, data_dir).dataloader_for(spec, train=False, field=field)
    t = cfg.train
    trainer = L.Trainer(
        accelerator=t.accelerator,
        devices=1,
        precision=t.precision,
        logger=False,
        enable_checkpointing=False,
        enable_model_summary=False,
        deterministic="warn" if t.deterministic else None,
        default_root_dir=str(run_dir),
        callbacks=[_progress_bar()],
    )
    trainer.test(module, dataloaders=loader, verbose=False)
    return {k: float(v) for k, v in trainer.callback_metrics.items() if k.startswith(f"{split}/")}


def _logged_thresholds(run, channels=fmt.CHANNELS) -> list[float] | None:
    """The run's validation-selected thresholds of ``channels`` (params ``eval.threshold_<channel>``), or None if
    not selected yet."""
    params = run.data.params
    keys = threshold_params(channels)
    if not all(k in params for k in keys):
        return None
    return [float(params[k]) for k in keys]


def _grid_index(grid: list[float], value: float) -> int:
    """Index of ``value`` in the threshold grid (it was selected from it)."""
    i = min(range(len(grid)), key=lambda k: abs(grid[k] - value))
    if abs(grid[i] - value) > 1e-9:
        raise BevbenchError(f"logged threshold {value} is not on train.threshold_grid {grid}", field="eval.threshold")
    return i


def _select_and_log(mlflow_client, run_id: str, cfg: Config, val_curve, run_dir: Path) -> list[float]:
    """Select each channel's threshold on the validation IoU curve ``[T,C]``; log params and the selection file."""
    from mlflow.entities import Param

    from bevbench.training.metrics import curve_frame, select_thresholds

    grid = [float(v) for v in cfg.train.threshold_grid]
    channels = list(cfg.bev.channels)
    thresholds = select_thresholds(val_curve, grid, fallback=float(cfg.train.threshold))
    mlflow_client.log_batch(run_id, params=[Param(k, repr(v)) for k, v in zip(threshold_params(channels), thresholds)])
    table = curve_frame(val_curve, grid, channels)
    record = {"routes": cfg.loader.val, "grid": grid, "thresholds": dict(zip(channels, thresholds)),
              "iou_vs_threshold": {c: [None if v != v else float(v) for v in table[c]] for c in channels}}
    path = run_dir / "eval" / SELECTION_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    fmt.atomic_write_json(path, record)
    mlflow_client.log_artifact(run_id, str(path), "eval")
    return thresholds


def _progress_bar():
    from lightning.pytorch.callbacks import RichProgressBar

    return RichProgressBar()
