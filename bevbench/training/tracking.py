"""MLflow helpers: tracking URI resolution, the experiment, the Lightning logger, the run's config.

Tracking URI, first that is set: ``train.tracking_uri`` (the CLI's ``--tracking-uri``), ``$MLFLOW_TRACKING_URI``,
then ``sqlite:///<cwd>/mlflow.db`` (absolute). For a sqlite URI, a new experiment stores its artifacts in
``mlruns/`` beside the database file, whatever the working folder of later jobs.

Several processes on one sqlite file (two sweeps, a sweep and a report): MLflow creates and migrates the schema
of a new database when a process first opens it (alembic), and two processes doing that at once corrupt the
migration. :func:`client` serialises that first open across processes with a file lock ``<db>.lock`` beside the
database (``filelock``); after it, SQLite's own locking with MLflow's 20 s busy timeout serialises the writes.
"""
from __future__ import annotations

import json
import os
import tempfile
import time
from argparse import Namespace
from pathlib import Path
from typing import Any

from lightning.pytorch.loggers import MLFlowLogger
from lightning.pytorch.utilities.rank_zero import rank_zero_only

from bevbench.config import Config
from bevbench.errors import BevbenchError

#: MLflow's limit on a parameter value (characters).
MAX_PARAM_CHARS = 6000
#: Artifact file of the full resolved config in every run.
CONFIG_ARTIFACT = "config.json"
#: Tag names every training run carries.
RUN_TAGS = ("model", "loss", "cameras", "seed")
#: How long a process waits for another one's creation of a sqlite store (seconds).
STORE_LOCK_TIMEOUT_S = 300.0
_OPENED: set[str] = set()  # sqlite URIs whose store this process has opened (under the lock)


def default_tracking_uri() -> str:
    """``sqlite:///<absolute cwd>/mlflow.db``."""
    return f"sqlite:///{(Path.cwd() / 'mlflow.db').resolve()}"


def resolve_tracking_uri(uri: str | None = None) -> str:
    """The tracking URI to use: ``uri`` if given, else ``$MLFLOW_TRACKING_URI``, else :func:`default_tracking_uri`."""
    if uri:
        return str(uri)
    env = os.environ.get("MLFLOW_TRACKING_URI", "").strip()
    return env or default_tracking_uri()


def sqlite_path(uri: str) -> Path | None:
    """The database file of a ``sqlite:///`` URI, else None."""
    prefix = "sqlite:///"
    return Path(uri[len(prefix):]) if uri.startswith(prefix) else None


def store_lock(db: Path):
    """The inter-process lock ``<db>.lock`` that serialises the creation/migration of a sqlite store."""
    from filelock import FileLock

    return FileLock(f"{db}.lock", timeout=STORE_LOCK_TIMEOUT_S)


def client(tracking_uri: str):
    """An ``MlflowClient`` for ``tracking_uri`` (the sqlite file's folder is created if needed).

    The first client of a sqlite URI in a process opens (and on a new file creates and migrates) the store while
    holding :func:`store_lock`; MLflow caches the store per URI, so later clients, Lightning's logger included,
    reuse it without the lock.
    """
    from filelock import Timeout
    from mlflow.tracking import MlflowClient

    db = sqlite_path(tracking_uri)
    if db is None or tracking_uri in _OPENED:
        return MlflowClient(tracking_uri)
    db.parent.mkdir(parents=True, exist_ok=True)
    try:
        with store_lock(db):
            mlflow_client = MlflowClient(tracking_uri)
    except Timeout as exc:
        raise BevbenchError(f"another process has held the store lock for {STORE_LOCK_TIMEOUT_S:.0f} s",
                            path=f"{db}.lock", field="tracking_uri") from exc
    _OPENED.add(tracking_uri)
    return mlflow_client


def ensure_experiment(mlflow_client, name: str, tracking_uri: str) -> str:
    """Id of experiment ``name``, created if missing (artifacts beside a sqlite database).

    Safe when several processes or machines create it at the same moment: the loser of the race reads the
    winner's experiment.
    """
    from mlflow.exceptions import MlflowException

    exp = mlflow_client.get_experiment_by_name(name)
    if exp is not None and exp.lifecycle_stage != "deleted":
        return exp.experiment_id
    if exp is not None:
        raise BevbenchError(f"experiment {name!r} is deleted in {tracking_uri}; restore it or pick another", field="train.experiment")
    db = sqlite_path(tracking_uri)
    location = (db.parent / "mlruns").resolve().as_uri() if db is not None else None
    try:
        return mlflow_client.create_experiment(name, artifact_location=location)
    except MlflowException:  # created concurrently by another process or machine
        exp = mlflow_client.get_experiment_by_name(name)
        if exp is None or exp.lifecycle_stage == "deleted":
            raise
        return exp.experiment_id


def get_run(mlflow_client, run_id: str, tracking_uri: str):
    """The MLflow run ``run_id``; an unknown id is a :class:`BevbenchError`."""
    from mlflow.exceptions import MlflowException

    try:
        return mlflow_client.get_run(run_id)
    except MlflowException as exc:
        raise BevbenchError(f"no MLflow run {run_id!r} in {tracking_uri}", field="run") from exc


def config_params(cfg: Config) -> dict[str, str]:
    """``Config.flat()`` as MLflow params (strings; lists JSON-encoded, cut at MLflow's limit)."""
    out = {}
    for key, value in cfg.flat().items():
        text = value if isinstance(value, str) else json.dumps(value)
        out[key] = text[:MAX_PARAM_CHARS]
    return out


class BevMLFlowLogger(MLFlowLogger):
    """Lightning's MLFlowLogger, logging a module's ``{"config": dict}`` hparams as flat ``section.key`` params."""

    @rank_zero_only
    def log_hyperparams(self, params: Any) -> None:  # noqa: D102 (see MLFlowLogger)
        from mlflow.entities import Param

        params = dict(vars(params) if isinstance(params, Namespace) else params)
        if isinstance(params.get("config"), dict):
            flat = config_params(Config.from_dict(params["config"]))
        else:
            flat = {k: str(v)[:MAX_PARAM_CHARS] for k, v in params.items()}
        existing = self.experiment.get_run(self.run_id).data.params
        todo = [Param(k, v) for k, v in flat.items() if k not in existing]
        for i in range(0, len(todo), 100):
            self.experiment.log_batch(run_id=self.run_id, params=todo[i : i + 100])


def make_logger(
    tracking_uri: str, experiment: str, run_name: str, *, tags: dict[str, str] | None = None, run_id: str | None = None
) -> BevMLFlowLogger:
    """A logger on a new run ``run_name`` (with ``tags``) in ``experiment``, or on the existing ``run_id``.

    With ``run_id`` nothing is created (the path of a DDP rank > 0 attaching to rank 0's run).
    """
    mlflow_client = client(tracking_uri)
    if run_id is not None:
        get_run(mlflow_client, run_id, tracking_uri)
    else:
        ensure_experiment(mlflow_client, experiment, tracking_uri)
    return BevMLFlowLogger(
        experiment_name=experiment, run_name=run_name, tracking_uri=tracking_uri, tags=dict(tags or {}), run_id=run_id
    )


def log_config(mlflow_client, run_id: str, cfg: Config) -> None:
    """Log the full resolved config: flat params (new keys only) and the ``config.json`` artifact."""
    from mlflow.entities import Param

    existing = mlflow_client.get_run(run_id).data.params
    todo = [Param(k, v) for k, v in config_params(cfg).items() if k not in existing]
    for i in range(0, len(todo), 100):
        mlflow_client.log_batch(run_id, params=todo[i : i + 100])
    mlflow_client.log_text(run_id, cfg.to_json(), CONFIG_ARTIFACT)


def log_dataset(mlflow_client, run_id: str, data_dir: str | Path, frames: dict[str, int], routes: dict[str, str]) -> None:
    """Log the run's dataset as an MLflow dataset input (the UI's Dataset column): name = the folder's name,
    digest = :func:`bevbench.data.format.dataset_digest` (so runs on different data are told apart), source =
    the absolute folder, profile = the manifest's frames per split and whether the files carry checksums. The
    input's tags give what this run loaded: ``frames.<split>`` (after ``--skip-bad``) and ``routes.<split>``.
    Logging the same dataset again (a resume) adds nothing."""
    from mlflow.entities import Dataset, DatasetInput, InputTag

    from bevbench.data import format as fmt

    root = Path(data_dir).resolve()
    meta = fmt.read_manifest(root)
    checked = [(fmt.route_dir(root, t, r) / fmt.CHECKSUMS).is_file() for t, r in fmt.list_routes(root)]
    profile = {"source": meta.get("source"), "frames": fmt.manifest_split_frames(meta),
               "checksums": "crc32" if checked and all(checked) else ("partial" if any(checked) else "none")}
    dataset = Dataset(name=root.name, digest=fmt.dataset_digest(root), source_type="local", source=json.dumps({"uri": str(root)}),
                      profile=json.dumps(profile, sort_keys=True))  # MLflow's own form of a local folder source
    tags = [InputTag("mlflow.data.context", "training")]
    tags += [InputTag(f"frames.{k}", str(v)) for k, v in frames.items()] + [InputTag(f"routes.{k}", str(v)) for k, v in routes.items()]
    _log_inputs_retrying(mlflow_client, run_id, [DatasetInput(dataset, tags)])


def _log_inputs_retrying(mlflow_client, run_id: str, inputs: list, attempts: int = 5) -> None:
    """``log_inputs``, retried when another process inserted the same dataset between MLflow's check and its
    insert (two sweep workers of one experiment starting together: ``UNIQUE constraint failed: datasets...``).
    The retry finds the row the other process wrote and only links it to this run."""
    for attempt in range(attempts):
        try:
            mlflow_client.log_inputs(run_id, datasets=inputs)
            return
        except Exception as exc:  # RestException from a server, MlflowException or IntegrityError from sqlite
            text = str(exc)
            if attempt == attempts - 1 or not ("UNIQUE constraint failed" in text or "IntegrityError" in text):
                raise
            time.sleep(0.2 * (attempt + 1))


def load_run_config(mlflow_client, run_id: str) -> Config:
    """The :class:`Config` a run logged (its ``config.json`` artifact)."""
    with tempfile.TemporaryDirectory() as tmp:
        try:
            path = mlflow_client.download_artifacts(run_id, CONFIG_ARTIFACT, tmp)
        except Exception as exc:  # MlflowException or OSError: the artifact is not there
            raise BevbenchError(f"run {run_id} has no {CONFIG_ARTIFACT} artifact (not a bevbench training run?)", field="run") from exc
        return Config.from_dict(json.loads(Path(path).read_text()))


def download_artifact(mlflow_client, run_id: str, artifact: str, dst: str | Path) -> Path:
    """Download one artifact of a run into ``dst``; a missing artifact is a :class:`BevbenchError`."""
    Path(dst).mkdir(parents=True, exist_ok=True)
    try:
        return Path(mlflow_client.download_artifacts(run_id, artifact, str(dst)))
    except Exception as exc:
        raise BevbenchError(f"run {run_id} has no artifact {artifact!r}", field="run") from exc
