"""The BEV channels of a robustness run: each child is scored on its own ``bev.channels`` (road, lane, route, then
optional vehicle / pedestrian); the loader reads their union once and every model gets its own channels.

``models`` are :class:`bevbench.robustness.runner.LoadedModel` (``label``, ``channels``).
"""
from __future__ import annotations

from pathlib import Path

from bevbench.config import OPTIONAL_CHANNELS, STUDY_CHANNELS
from bevbench.data import format as fmt
from bevbench.errors import BevbenchError


def union_channels(models: list) -> list[str]:
    """Every BEV channel some model predicts, in ``bev.channels`` order (road, lane, route, vehicle, pedestrian)."""
    wanted = {c for m in models for c in m.channels}
    return [c for c in (*STUDY_CHANNELS, *OPTIONAL_CHANNELS) if c in wanted]


def check_stored_channels(models: list, folder: str | Path, field: str) -> list[str]:
    """The BEV channels stored in ``folder``'s dataset.json; a model predicting one it lacks is a one-line
    :class:`BevbenchError` naming the manifest, ``bev_channels`` and the model."""
    path = Path(folder) / fmt.MANIFEST
    stored = fmt.manifest_bev_channels(fmt.read_manifest(folder), path)
    for m in models:
        missing = [c for c in m.channels if c not in stored]
        if missing:
            raise BevbenchError(f"{m.label} ({field}) predicts BEV channel(s) {', '.join(missing)} that the dataset does not store "
                                f"(its {fmt.BEV_CHANNELS_KEY} is {', '.join(stored)}); evaluate it on a dataset generated with them",
                                path=path, field=fmt.BEV_CHANNELS_KEY)
    return stored
