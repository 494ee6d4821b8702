"""Reading a sweep back from MLflow: the parent run, its children, metric histories and per-frame artifacts.

A sweep is a parent run tagged ``bevbench.sweep=1`` with one nested child per (model, loss, cameras, seed)
(tag ``mlflow.parentRunId``), each named ``{model}-{loss}-{n}cam``. Everything here goes through
``mlflow.search_runs`` (pandas) and the tracking client; nothing else is read.
"""
from __future__ import annotations

import contextlib
import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from bevbench.errors import BevbenchError

SWEEP_TAG = "bevbench.sweep"
#: Where a child's per-frame IoU table of one split lives among its artifacts.
PER_FRAME_ARTIFACT = "eval/{split}/per_frame.parquet"
#: The same for the evaluation's blind pass (every camera image the normalisation's mean image; runs evaluated
#: before the blind baseline have none).
BLIND_PER_FRAME_ARTIFACT = "eval/{split}/per_frame_blind.parquet"
PER_FRAME_COLUMNS = ("town", "route", "frame", "segment", "iou_road", "iou_lane", "iou_route")
#: Where a child's dataset-level IoU at each threshold of a fixed grid on one split lives (``bevbench evaluate``).
THRESHOLD_ARTIFACT = "eval/{split}/iou_vs_threshold.csv"
THRESHOLD_COLUMNS = ("threshold", "road", "lane", "route")


def tracking_uri(uri: str | None = None) -> str:
    """The tracking URI: ``uri`` > ``$MLFLOW_TRACKING_URI`` > ``sqlite:///<cwd>/mlflow.db`` (the team's rule)."""
    try:  # the training package owns the rule; use it when present
        from bevbench.training.tracking import resolve_tracking_uri  # type: ignore[attr-defined]

        return resolve_tracking_uri(uri or None)
    except ImportError:
        pass
    if uri:
        return uri
    if os.environ.get("MLFLOW_TRACKING_URI"):
        return os.environ["MLFLOW_TRACKING_URI"]
    return f"sqlite:///{Path.cwd() / 'mlflow.db'}"


@dataclass
class Sweep:
    """A sweep read from MLflow.

    ``runs`` has one row per finished-or-not child run (``mlflow.search_runs`` columns: ``run_id``,
    ``metrics.*``, ``params.*``, ``tags.*``) plus ``label`` (``cvt-l1-4cam``), ``model``, ``loss``,
    ``cameras`` (int) and ``seed`` (int).
    """

    parent_id: str
    parent_name: str
    experiment_id: str
    uri: str
    runs: pd.DataFrame
    parent_params: dict[str, str] = field(default_factory=dict)
    parent_tags: dict[str, str] = field(default_factory=dict)

    @property
    def labels(self) -> list[str]:
        from bevbench.report.tables import order_models

        return order_models(self.runs["label"])

    def client(self):
        import mlflow

        return mlflow.MlflowClient(tracking_uri=self.uri)


def _label(row: pd.Series) -> str:
    """The model label of a child: its grid entry name (tag ``bevbench.grid_entry``), else its run name, else
    ``{model}-{loss}-{n}cam`` from its tags."""
    for key in ("tags.bevbench.grid_entry", "tags.mlflow.runName"):
        name = row.get(key)
        if isinstance(name, str) and name:
            return name
    model, loss, cams = row.get("tags.model"), row.get("tags.loss"), row.get("tags.cameras")
    if isinstance(model, str) and isinstance(loss, str) and cams is not None and str(cams) not in ("", "nan"):
        return f"{model}-{loss}-{int(float(cams))}cam"
    return str(row["run_id"])[:8]


def _first(row: pd.Series, *keys: str, default: Any = None) -> Any:
    for key in keys:
        value = row.get(key)
        if value is not None and not (isinstance(value, float) and pd.isna(value)) and value != "":
            return value
    return default


def load_sweep(sweep_id: str | None = None, uri: str | None = None) -> Sweep:
    """Read a sweep: ``sweep_id`` is the parent run id (default: the latest run tagged ``bevbench.sweep=1``).

    Raises :class:`BevbenchError` (field ``--sweep``) when there is no such sweep or it has no children.
    """
    import mlflow
    from mlflow.exceptions import MlflowException

    uri = tracking_uri(uri)
    client = mlflow.MlflowClient(tracking_uri=uri)
    if sweep_id:
        try:
            parent = client.get_run(sweep_id)
        except MlflowException as exc:
            raise BevbenchError(f"no run {sweep_id!r} in {uri}", field="--sweep") from exc
        if parent.data.tags.get(SWEEP_TAG) != "1":
            raise BevbenchError(f"run {sweep_id} is not a sweep (no tag {SWEEP_TAG}=1)", field="--sweep")
    else:
        experiments = [e.experiment_id for e in client.search_experiments()]
        found = client.search_runs(
            experiments, filter_string=f"tags.`{SWEEP_TAG}` = '1'", order_by=["attributes.start_time DESC"], max_results=1
        ) if experiments else []
        if not found:
            raise BevbenchError(f"no sweep found in {uri} (run `bevbench sweep` first)", field="--sweep")
        parent = found[0]
    exp_id = parent.info.experiment_id
    mlflow.set_tracking_uri(uri)
    runs = mlflow.search_runs(
        experiment_ids=[exp_id], filter_string=f"tags.mlflow.parentRunId = '{parent.info.run_id}'", output_format="pandas"
    )
    if runs.empty:
        raise BevbenchError(f"sweep {parent.info.run_id} has no child runs", field="--sweep")
    runs = runs.copy()
    runs["label"] = runs.apply(_label, axis=1)
    runs["model"] = runs.apply(lambda r: str(_first(r, "tags.model", "params.model.name", default=r["label"].split("-")[0])), axis=1)
    runs["loss"] = runs.apply(lambda r: str(_first(r, "tags.loss", "params.train.loss", default="")), axis=1)
    runs["cameras"] = runs.apply(lambda r: int(float(_first(r, "tags.cameras", "params.loader.cameras", default=0))), axis=1)
    runs["seed"] = runs.apply(lambda r: int(float(_first(r, "tags.seed", "params.train.seed", default=0))), axis=1)
    return Sweep(
        parent_id=parent.info.run_id,
        parent_name=parent.info.run_name or parent.info.run_id,
        experiment_id=exp_id,
        uri=uri,
        runs=runs.reset_index(drop=True),
        parent_params=dict(parent.data.params),
        parent_tags=dict(parent.data.tags),
    )


def metric_history(sweep: Sweep, run_id: str, key: str) -> pd.DataFrame:
    """One metric's history of a run: columns ``step``, ``value``, ``epoch`` (1-based; see below), sorted.

    Per-epoch metrics are logged once per epoch; ``epoch`` is the 1-based position in step order, or, when
    the run also logs an ``epoch`` metric (Lightning does), the epoch logged at the same step plus one.
    """
    client = sweep.client()
    hist = client.get_metric_history(run_id, key)
    df = pd.DataFrame([(m.step, m.value, m.timestamp) for m in hist], columns=["step", "value", "timestamp"])
    df = df.sort_values(["step", "timestamp"]).drop_duplicates("step", keep="last").reset_index(drop=True)
    df["epoch"] = range(1, len(df) + 1)
    if not df.empty:
        ep = client.get_metric_history(run_id, "epoch")
        if ep:
            by_step = {m.step: int(m.value) + 1 for m in ep}
            if all(s in by_step for s in df["step"]):
                df["epoch"] = [by_step[s] for s in df["step"]]
    return df.drop(columns="timestamp")


def download_artifact(sweep: Sweep, run_id: str, path: str, dst: str | Path) -> Path | None:
    """Download one artifact of a run into the folder ``dst`` (the caller owns it); None when the run lacks it."""
    import mlflow
    from mlflow.exceptions import MlflowException

    dst = Path(dst)
    dst.mkdir(parents=True, exist_ok=True)
    try:
        local = mlflow.artifacts.download_artifacts(run_id=run_id, artifact_path=path, dst_path=str(dst), tracking_uri=sweep.uri)
    except (MlflowException, OSError):
        return None
    return Path(local) if Path(local).exists() else None


def _read_child_table(sweep: Sweep, run_id: str, artifact: str, read, dst: Path) -> pd.DataFrame | None:
    """One child's table ``artifact`` read with ``read`` (None when the run lacks it)."""
    local = download_artifact(sweep, run_id, artifact, dst)
    if local is None:
        return None
    try:
        return read(local)
    except (ValueError, OSError) as exc:
        raise BevbenchError(f"unreadable table ({exc})", path=f"runs:/{run_id}/{artifact}") from exc


def _stacked(sweep: Sweep, artifact: str, columns: tuple[str, ...], read, cache_dir: str | Path | None) -> pd.DataFrame:
    """Every child's table ``artifact`` (read with ``read``), stacked, with ``label``, ``model``, ``seed``,
    ``run_id`` added; children without it are left out; a table lacking ``columns`` is a :class:`BevbenchError`."""
    frames = []
    with contextlib.ExitStack() as stack:  # no cache_dir: one temp folder, removed once the tables are read
        root = Path(cache_dir) if cache_dir else Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="bevbench-report-")))
        for _, row in sweep.runs.iterrows():
            df = _read_child_table(sweep, row["run_id"], artifact, read, root / row["run_id"])
            if df is None:
                continue
            missing = [c for c in columns if c not in df.columns]
            if missing:
                raise BevbenchError(f"table lacks columns {missing}", path=f"runs:/{row['run_id']}/{artifact}")
            frames.append(df.assign(label=row["label"], model=row["model"], seed=row["seed"], run_id=row["run_id"]))
    if not frames:
        return pd.DataFrame(columns=[*columns, "label", "model", "seed", "run_id"])
    return pd.concat(frames, ignore_index=True)


def per_frame(sweep: Sweep, split: str, cache_dir: str | Path | None = None) -> pd.DataFrame:
    """Every child's per-frame IoU on ``split``, stacked, with ``label``, ``model``, ``seed``, ``run_id`` added.

    Children without the artifact are left out (the report names them). Columns: PER_FRAME_COLUMNS + those.
    """
    out = _stacked(sweep, PER_FRAME_ARTIFACT.format(split=split), PER_FRAME_COLUMNS, pd.read_parquet, cache_dir)
    if len(out):
        out["route"] = out["route"].astype(int)
        out["frame"] = out["frame"].astype(int)
    return out


def per_frame_blind(sweep: Sweep, split: str, cache_dir: str | Path | None = None) -> pd.DataFrame:
    """Every child's per-frame IoU of the blind pass on ``split`` (artifact :data:`BLIND_PER_FRAME_ARTIFACT`),
    stacked like :func:`per_frame`; empty for sweeps evaluated before the blind baseline."""
    out = _stacked(sweep, BLIND_PER_FRAME_ARTIFACT.format(split=split), PER_FRAME_COLUMNS, pd.read_parquet, cache_dir)
    if len(out):
        out["route"] = out["route"].astype(int)
        out["frame"] = out["frame"].astype(int)
    return out


def threshold_curves(sweep: Sweep, split: str, cache_dir: str | Path | None = None) -> pd.DataFrame:
    """Every child's dataset-level IoU against the threshold on ``split`` (artifact :data:`THRESHOLD_ARTIFACT`,
    columns :data:`THRESHOLD_COLUMNS`), stacked like :func:`per_frame`; empty for runs evaluated before the
    evaluation logged it."""
    out = _stacked(sweep, THRESHOLD_ARTIFACT.format(split=split), THRESHOLD_COLUMNS, pd.read_csv, cache_dir)
    for c in THRESHOLD_COLUMNS:
        out[c] = pd.to_numeric(out[c], errors="coerce")
    return out


def run_config(sweep: Sweep, run_id: str):
    """The resolved :class:`bevbench.config.Config` of a child (its ``config.json`` artifact)."""
    from bevbench.config import Config

    with tempfile.TemporaryDirectory(prefix="bevbench-report-") as tmp:
        local = download_artifact(sweep, run_id, "config.json", tmp)
        if local is None:
            raise BevbenchError("run has no config.json artifact", path=f"runs:/{run_id}", field="config.json")
        text = local.read_text()
    try:
        return Config.from_dict(json.loads(text))
    except json.JSONDecodeError as exc:
        raise BevbenchError(f"malformed JSON ({exc})", path=f"runs:/{run_id}/config.json") from exc
