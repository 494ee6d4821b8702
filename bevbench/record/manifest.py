"""The recorder's ``dataset.json`` (source ``carla``): refuse a folder of another source, grid or rig; create or
extend the manifest with the complete routes, their splits, the recording settings and the traffic.
"""
from __future__ import annotations

from dataclasses import asdict
from pathlib import Path
from typing import Any

from bevbench.config import Config
from bevbench.data import format as fmt
from bevbench.errors import BevbenchError
from bevbench.record.actors import dynamic_channels
from bevbench.record.job import RecordJob, RouteResult
from bevbench.record.schedule import split_of


def _existing_manifest(out: Path, cfg: Config) -> dict[str, Any]:
    """The folder's ``dataset.json`` without format/version ({} when none); another source, BEV grid or rig is an
    error naming the file."""
    path = out / fmt.MANIFEST
    if not path.is_file():
        return {}
    meta = fmt.read_manifest(out)
    if meta.get("source") != "carla":
        raise BevbenchError(f"this folder holds a {meta.get('source')!r} dataset; record into another --out", path=path, field="source")
    for key, now in (("bev", asdict(cfg.bev)), ("rig", [asdict(c) for c in cfg.rig])):
        if meta.get(key) != now:
            raise BevbenchError(f"this folder was recorded with another {key} (preset or --set); use the same settings", path=path, field=key)
    meta.pop("format", None)
    meta.pop("version", None)
    return meta


def _write_manifest(job: RecordJob, cfg: Config, server_desc: str, results: list[RouteResult], calibration,
                    traffic: dict[str, Any] | None = None) -> None:
    """Create or extend ``dataset.json`` (source ``carla``) with the complete routes in ``results``; ``traffic``
    (this run's settings and spawned counts) goes under ``traffic.<town>``, and a BEV with dynamic channels lists
    its channels (:func:`_channels_meta`)."""
    meta = _existing_manifest(job.out, cfg)
    routes = dict(meta.get("routes", {}))
    for r in results:
        routes[f"{r.town}:{r.route_id:02d}"] = {"frames": r.frames}
    splits: dict[str, list[str]] = {"train": [], "val": [], "test": []}
    for key in sorted(routes):
        town, rid = key.split(":")
        split = split_of(town, int(rid), cfg)
        if split:
            splits[split].append(key)
    meta.update(
        source="carla",
        server=server_desc,
        bev=asdict(cfg.bev),
        rig=[asdict(c) for c in cfg.rig],
        cameras=list(calibration),
        routes=routes,
        splits=splits,
        record={"mode": cfg.record.mode, "fixed_delta_s": cfg.record.fixed_delta_s, "vehicle": cfg.record.vehicle,
                **({"noise": cfg.record.noise} if cfg.record.mode == "drive" else {})},
        config=cfg.to_dict(),
    )
    if traffic is not None:
        meta["traffic"] = {**meta.get("traffic", {}), job.town: traffic}
    if dynamic_channels(cfg.bev.channels):
        meta.update(_channels_meta(cfg))
    fmt.write_manifest(job.out, meta)


def _channels_meta(cfg: Config) -> dict[str, Any]:
    """The manifest's channel list, as the generator writes it (``format.bev_channels_meta`` where the format
    module has it, else ``{"bev_channels": [...]}``)."""
    helper = getattr(fmt, "bev_channels_meta", None)
    return dict(helper(list(cfg.bev.channels))) if helper else {"bev_channels": list(cfg.bev.channels)}
