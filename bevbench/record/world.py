"""The recorder's world set-up: the town-layer seam, the server's world and map, the camera rig.

:func:`prepare_world` loads the job's world into the server (a CARLA map by name, our procedural town, or an
OpenDRIVE file), stores the server's own ``to_opendrive()`` text as ``<out>/<town>/map.xodr`` and builds the
Town from that file through the :class:`TownLayer` -- the BEV ground truth of a recorded dataset goes through
the same town layer as a generated one. :func:`rig_specs` turns ``cfg.rig`` into the server's camera specs.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from bevbench.config import Config
from bevbench.data import format as fmt
from bevbench.errors import BevbenchError
from bevbench.record.job import RecordJob
from bevbench.record.server import CameraSpec, Server

#: Maps the server knows by name (``client.load_world``): CARLA 0.9.16's towns (with the additional maps), the
#: layered ``_Opt`` variants included. There is no ``Town10``: it is ``Town10HD`` / ``Town10HD_Opt``.
CARLA_MAPS = (
    tuple(f"Town{i:02d}{opt}" for i in range(1, 8) for opt in ("", "_Opt"))
    + ("Town10HD", "Town10HD_Opt", "Town11", "Town12", "Town13", "Town15")
)


@dataclass
class TownLayer:
    """The town-layer calls the recorder makes (default: :mod:`bevbench.towns`)."""

    load_town: Callable
    load_routes: Callable
    frame_pose: Callable
    segment_at: Callable
    bev_targets: Callable  # (town, grid, bev_cfg) -> object with .targets(route, s_m[, pose]) / .trajectory(...)
    embedded: tuple[str, ...]
    embedded_xodr: Callable | None = None  # name -> OpenDRIVE text of an embedded town (else load_town(name).xodr)

    @classmethod
    def default(cls) -> "TownLayer":
        from bevbench import towns

        return cls(
            towns.load_town, towns.load_routes, towns.frame_pose, towns.segment_at, towns.BevTargets,
            tuple(towns.EMBEDDED_TOWNS), getattr(towns, "embedded_xodr", None),
        )


def rig_specs(cfg: Config) -> tuple[list[CameraSpec], dict[str, dict[str, Any]]]:
    """Camera specs for the server and the ``calibration.json`` entries, both from ``cfg.rig``, in rig order."""
    from bevbench.render.rig import build_rig, rig_calibration

    rig = build_rig(cfg.rig, source="config")
    specs = [CameraSpec(c.name, *c.pose, fov=c.fov, width=c.width, height=c.height) for c in rig]
    return specs, rig_calibration(rig)


def prepare_world(server: Server, job: RecordJob, layer: TownLayer, cfg: Config) -> tuple[Any, Path]:
    """Load the job's world into the server, store the server's map as ``<out>/<town>/map.xodr``, build the Town.

    Returns (Town built from that file through the town layer, path of the file). A folder recorded from a
    different map is an error naming the file.
    """
    nav = {"pedestrian_navigation": True} if float(cfg.generate.pedestrians_per_km) > 0 else {}  # walkers need a navmesh
    procedural = job.procedural or (job.xodr_file is None and job.town in layer.embedded and job.town not in CARLA_MAPS)
    if job.xodr_file is not None:
        path = Path(job.xodr_file)
        if not path.is_file():
            raise BevbenchError("no such OpenDRIVE file", path=path, field="--xodr")
        server.load_opendrive(path.read_text(), **nav)
    elif procedural:
        if job.town not in layer.embedded:
            raise BevbenchError(f"no embedded procedural town {job.town!r}; valid: {', '.join(layer.embedded)}", field="--town")
        xodr = layer.embedded_xodr(job.town) if layer.embedded_xodr else layer.load_town(job.town, cfg=cfg.town).xodr
        server.load_opendrive(xodr, **nav)
    else:
        server.load_map(job.town)
    text = server.opendrive()
    if not text.strip():
        raise BevbenchError(f"the server returned an empty OpenDRIVE map for {job.town!r}", path=server.describe())
    map_path = job.out / job.town / "map.xodr"
    if map_path.is_file():
        if map_path.read_text() != text:
            raise BevbenchError(
                f"the server's map ({server.map_name()}) differs from the one this folder was recorded from; "
                f"record into another --out or delete {map_path.parent}",
                path=map_path,
            )
    else:
        fmt.atomic_write_text(map_path, text)
    return layer.load_town(job.town, xodr=map_path, cfg=cfg.town), map_path
