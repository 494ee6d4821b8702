"""Evaluation of a trained run: :func:`evaluate` its best checkpoint on any routes (a test loop per split, the
per-frame table, the summary, the IoU-against-threshold curve), with the per-channel thresholds selected once
on the validation routes, and :func:`routes_for` (a town or a ``town:route`` list as a route list).

Outputs, in the run folder ``<train.runs_dir>/<run name>/`` and as the run's artifacts::

    eval/<split>/per_frame.parquet, summary.json, iou_vs_threshold.csv   of each evaluate()
    eval/threshold_selection.json   the per-channel thresholds selected on the validation routes (once)
"""
from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

from bevbench.config import Config, parse_route_list
from bevbench.data import format as fmt
from bevbench.errors import BevbenchError, unknown_name
from bevbench.training.setup import BEST, seed

#: Evaluation outputs, locally ``<run dir>/eval/<split>/`` and as the run's artifacts ``eval/<split>/``.
PER_FRAME_FILE, SUMMARY_FILE = "per_frame.parquet", "summary.json"
#: Per split: dataset-level IoU at each ``train.threshold_grid`` value (columns threshold, road, lane, route).
CURVE_FILE = "iou_vs_threshold.csv"
#: The per-frame IoU of the blind pass (same columns as PER_FRAME_FILE).
BLIND_PER_FRAME_FILE = "per_frame_blind.parquet"
#: The same for the blind pass (every camera image the normalisation's mean image, the route raster kept).
BLIND_CURVE_FILE = "iou_vs_threshold_blind.csv"
#: Once per run, ``eval/threshold_selection.json``: the thresholds selected on the validation routes, and why.
SELECTION_FILE = "threshold_selection.json"
#: Params of the validation-selected thresholds of the study's channels, in order (:func:`threshold_params`).
THRESHOLD_PARAMS = tuple(f"eval.threshold_{c}" for c in fmt.CHANNELS)


def threshold_params(channels) -> tuple[str, ...]:
    """Params of the validation-selected thresholds of ``channels`` (``eval.threshold_<channel>``), in order."""
    return tuple(f"eval.threshold_{c}" for c in channels)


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

    The blind baseline: the same pass also runs every batch with every camera image replaced by the mean image of
    the model's normalisation (zeros after normalising), the route raster kept, at the same thresholds:
    ``{split}/blind/iou_<channel>`` and ``{split}/vision_gain/iou_<channel>`` (IoU minus blind IoU), their
    ``_valthr`` variants, ``eval/<split>/per_frame_blind.parquet`` (the blind pass's per-frame IoU, the columns of
    ``per_frame.parquet``) and ``eval/<split>/iou_vs_threshold_blind.csv``. A model whose vision gain is near 0 draws
    its BEV from the route raster, not from its cameras.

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
        _test_pass(module, cfg, data_dir, cfg.loader.val, "val", run_dir, field="loader.val (threshold selection)", blind=False)
        thresholds = _select_and_log(mlflow_client, run_id, cfg, module.threshold_curve, run_dir)
    metrics = _test_pass(module, cfg, data_dir, spec, split, run_dir, blind=True)
    curve = module.threshold_curve.numpy()  # [T,C] dataset-level IoU at each grid threshold
    blind_curve = module.blind_threshold_curve.numpy()  # [T,C] the same with every camera image the mean image
    if thresholds is None:  # this split is the validation routes: select on this very pass
        thresholds = _select_and_log(mlflow_client, run_id, cfg, curve, run_dir)
    for c, (name, thr) in enumerate(zip(channels, thresholds)):
        i = _grid_index(grid, thr)
        metrics[f"{split}/iou_{name}_valthr"] = float(curve[i, c])
        metrics[f"{split}/blind/iou_{name}_valthr"] = float(blind_curve[i, c])
        metrics[f"{split}/vision_gain/iou_{name}_valthr"] = float(curve[i, c] - blind_curve[i, c])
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
    blind_parquet = out_dir / BLIND_PER_FRAME_FILE
    tmp_parquet = out_dir / f".{BLIND_PER_FRAME_FILE}.tmp"
    module.blind_frame_table.frame().to_parquet(tmp_parquet, index=False)
    tmp_parquet.replace(blind_parquet)
    summary_path = out_dir / SUMMARY_FILE
    fmt.atomic_write_json(summary_path, summary)
    curve_csv = out_dir / CURVE_FILE
    fmt.atomic_write_text(curve_csv, curve_frame(curve, grid, channels).to_csv(index=False))
    blind_csv = out_dir / BLIND_CURVE_FILE
    fmt.atomic_write_text(blind_csv, curve_frame(blind_curve, grid, channels).to_csv(index=False))

    from mlflow.entities import Metric

    now = int(time.time() * 1000)
    mlflow_client.log_batch(run_id, metrics=[Metric(k, v, now, 0) for k, v in metrics.items()])
    for path in (parquet, summary_path, curve_csv, blind_parquet, blind_csv):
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


def _test_pass(module, cfg: Config, data_dir: Path, spec: str, split: str, run_dir: Path, field: str = "routes",
               blind: bool = True) -> dict[str, float]:
    """One test loop of ``module`` over the routes ``spec`` with metric prefix ``split``: the ``{split}/...``
    metrics; ``module.frame_table`` and ``module.threshold_curve`` hold the per-frame rows and the IoU curve;
    with ``blind`` the blind pass runs beside it (``{split}/blind/...``, ``module.blind_threshold_curve``)."""
    import lightning as L

    from bevbench.data.datamodule import BevDataModule

    module.eval_split = split
    module.blind_eval = bool(blind)
    seed(cfg)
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
