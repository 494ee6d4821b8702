"""The recorder's progress files ``<out>/.record/<town>/route_<id>.json``: what a partial route has written.

One file per route being recorded: format version, the settings the route was started with (its
*fingerprint*: a resume with other settings is refused, naming the setting), the index rows of the frames
written so far and, in drive mode, the ego / controller / noiser state after the last of them. Written
atomically after each frame's files, removed when the route's ``index.csv`` is written.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from bevbench.errors import BevbenchError

#: Version of the progress files under ``<out>/.record/``.
PROGRESS_VERSION = 1


def _progress_path(out: Path, town: str, route_id: int) -> Path:
    """``<out>/.record/<town>/route_<id>.json``."""
    return out / ".record" / town / f"route_{int(route_id):02d}.json"


def _read_progress(path: Path) -> dict[str, Any] | None:
    """The progress file's content (None when there is none); an unreadable one is an error naming the file."""
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
        if data.get("version") != PROGRESS_VERSION or not isinstance(data.get("rows"), list):
            raise ValueError("unknown progress version")
        return data
    except (json.JSONDecodeError, ValueError, AttributeError) as exc:
        raise BevbenchError(f"unreadable recorder progress file ({exc}); delete it and the route folder to re-record", path=path) from exc


def _check_fingerprint(path: Path, saved: dict[str, Any], now: dict[str, Any]) -> None:
    """Refuse a resume whose settings ``now`` differ from the ``saved`` fingerprint (error naming the setting)."""
    for key, value in now.items():
        if saved.get(key) != value:
            raise BevbenchError(
                f"this route was started with {key}={saved.get(key)!r}, now {value!r}: rerun with the same settings, "
                f"or delete {path} and the route folder to re-record it",
                path=path,
                field=key,
            )
