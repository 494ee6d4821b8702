"""The generator's ``dataset.json`` content (:func:`manifest_meta`: deterministic, no timestamps) and the final
per-split summary of what is on disk (:func:`dataset_summary`; :mod:`bevbench.data.generate`).
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from bevbench.config import Config
from bevbench.data.frames import split_drive_stats, traffic_meta
from bevbench.data.world import routes_file_list

if TYPE_CHECKING:
    from bevbench.data.plan import RoutePlan

SOURCE = "bevbench-renderer"


def manifest_meta(cfg: Config, plans: list[RoutePlan], rig_cal: dict[str, Any], *, xodr_dir=None, routes_file=None,
                  states: dict | None = None) -> dict[str, Any]:
    """The deterministic content of ``dataset.json`` (no timestamps, no absolute paths). ``states`` (the frame
    states per route) adds the driven ego's offset / heading statistics per split."""
    splits: dict[str, Any] = {}
    for p in plans:
        s = splits.setdefault(p.split, {"frames": 0, "routes": []})
        s["frames"] += p.frames
        s["routes"].append(p.to_dict())
    extra: dict[str, Any] = {}
    if len(cfg.bev.channels) > 3:
        from bevbench.data.format import bev_channels_meta

        extra.update(bev_channels_meta(cfg.bev.channels))
    if traffic_meta(cfg) is not None:
        extra["traffic"] = traffic_meta(cfg)
    return extra | {
        "source": SOURCE,
        "towns_source": "opendrive-files" if xodr_dir else "procedural",
        "routes_source": ", ".join(p.name for p in routes_file_list(routes_file)) or "embedded",
        "seed": int(cfg.generate.seed),
        "cameras": list(rig_cal),
        "rig": rig_cal,
        "bev": {"height": cfg.bev.height, "width": cfg.bev.width, "resolution": cfg.bev.resolution, "ego_offset_px": cfg.bev.ego_offset_px,
                "channels": list(cfg.bev.channels), "labels": cfg.bev.labels},
        "driver": {"name": cfg.generate.driver, "tick_s": cfg.generate.tick_s,
                   "stats": split_drive_stats(plans, states) if states else {}},
        "image_format": {"type": "jpeg", "quality": int(cfg.generate.jpeg_quality)},
        "splits": splits,
        "config": {"preset": cfg.preset, "generate": cfg.to_dict()["generate"] | {"workers": None}, "drive": cfg.to_dict()["drive"],
                   "bev": cfg.to_dict()["bev"],
                   "town": cfg.to_dict()["town"], "rig": cfg.to_dict()["rig"]},
    }


def dataset_summary(root: str | Path, plans: list[RoutePlan]) -> dict[str, dict[str, int]]:
    """Per split: frames, images, files and bytes actually on disk (the final summary, like the paper's list)."""
    from bevbench.data import format as fmt

    out: dict[str, dict[str, int]] = {}
    for p in plans:
        s = out.setdefault(p.split, {"routes": 0, "frames": 0, "images": 0, "files": 0, "bytes": 0})
        rdir = fmt.route_dir(root, p.town, p.route_id)
        s["routes"] += 1
        s["frames"] += p.frames
        for f in rdir.rglob("*"):
            if f.is_file() and not f.name.startswith("."):
                s["files"] += 1
                s["bytes"] += f.stat().st_size
                if f.suffix == ".jpg":
                    s["images"] += 1
    return out


def _jsonable(obj: Any) -> Any:
    """``obj`` as JSON reads it back (tuples as lists): what compares equal to a ``dataset.json`` read from disk."""
    import json

    return json.loads(json.dumps(obj, sort_keys=True))
