"""Where the report's route lies: the evaluated frames' poses from the dataset, the town's road raster and the
route densified at 1 m (for the route figure's map), each kept only when it agrees with the dataset."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from bevbench.data import format as fmt
from bevbench.errors import BevbenchError


def route_path(data_dir: Path | None, town: str, route: int) -> pd.DataFrame | None:
    """The route's poses from the dataset's ``index.csv`` (x, y, segment, s_m per frame), other routes attached."""
    if data_dir is None:
        return None
    rdir = fmt.route_dir(data_dir, town, route)
    if not (rdir / fmt.INDEX).is_file():
        return None
    path = fmt.read_index(rdir)
    path.attrs["route_id"] = int(route)
    others = []
    for t, r in fmt.list_routes(data_dir):
        if t == town and r != route and (fmt.route_dir(data_dir, t, r) / fmt.INDEX).is_file():
            others.append(fmt.read_index(fmt.route_dir(data_dir, t, r))[["x", "y"]])
    if others:
        path.attrs["background"] = pd.concat(others, ignore_index=True)
    return path


def town_map(town: str, data_dir: Path, path: pd.DataFrame | None, notes: list[str]) -> dict | None:
    """Road raster of the town the dataset was made from, or None (with a note) when it cannot be had.

    Procedural towns (manifest ``towns_source: procedural``) are rebuilt with :func:`bevbench.towns.load_town`;
    a ``towns_source`` folder holding ``<town>.xodr`` is parsed from that file. The map is kept only if most of
    the route's poses fall on its road (so a map from the wrong town is never drawn).
    """
    manifest = fmt.read_manifest(data_dir)
    source = str(manifest.get("towns_source", ""))
    try:
        from bevbench.towns import load_town

        if source == "procedural":
            t = load_town(town)
        elif source and (Path(source) / f"{town}.xodr").is_file():
            t = load_town(town, xodr=Path(source) / f"{town}.xodr")
        else:
            notes.append(f"town map of {town} not drawn: dataset towns_source {source or '(none)'!r} has no OpenDRIVE file for it")
            return None
    except (BevbenchError, ImportError) as exc:
        notes.append(f"town map of {town} not drawn: {exc}")
        return None
    road = t.raster.layer("road")
    if path is not None and len(path):
        cr = t.raster.world_to_pixel(path[["x", "y"]].to_numpy())
        c, r = np.round(cr[:, 0]).astype(int), np.round(cr[:, 1]).astype(int)
        inside = (r >= 0) & (r < road.shape[0]) & (c >= 0) & (c < road.shape[1])
        on_road = np.zeros(len(cr), bool)
        on_road[inside] = road[r[inside], c[inside]] > 0
        if on_road.mean() < 0.8:
            notes.append(f"town map of {town} not drawn: only {on_road.mean():.0%} of the route's poses lie on its road")
            return None
    out = {"road": road, "origin": t.raster.origin, "resolution": t.raster.resolution}
    out["dense"] = dense_route(t, manifest, path, notes)
    return out


def dense_route(town, manifest: dict, path: pd.DataFrame | None, notes: list[str]) -> pd.DataFrame | None:
    """The route densified at 1 m (x, y, s_m, segment) from :func:`bevbench.towns.load_routes`, kept only if
    the dataset's frames lie on it (median distance < 2 m), else None."""
    if path is None or not len(path):
        return None
    from bevbench.towns import load_routes

    src = str(manifest.get("routes_source", ""))
    rid = int(path.attrs.get("route_id", -1))
    try:
        routes = load_routes(town, None if src in ("embedded", "") else src, [rid])
    except (BevbenchError, OSError) as exc:
        notes.append(f"dense route path not drawn: {exc}")
        return None
    r = routes[0]
    dense = pd.DataFrame({"x": r.xy[:, 0], "y": r.xy[:, 1], "s_m": r.s, "segment": r.segment.astype(str)})
    d = np.linalg.norm(path[["x", "y"]].to_numpy()[:, None, :] - r.xy[None, :, :], axis=-1).min(axis=1)
    if float(np.median(d)) > 2.0:
        notes.append(f"dense route path not drawn: the dataset's frames lie {np.median(d):.1f} m (median) from it")
        return None
    return dense
