"""Benchmark of ``bevbench generate``: samples per second written to disk, peak memory, bytes per sample.

A sample is one frame: 4 camera images (256 x 144 JPEG in the paper preset), the BEV targets PNG and the
trajectory PNG, all written to disk. Renders the preset's training routes (Town01) capped at
``ceil(samples / routes)`` frames per route into a temporary folder with ``generate.workers`` processes, then
writes ``samples_per_s`` (rendering + writing, after the towns are built), ``setup_s``, ``peak_rss_mb``,
``bytes_per_sample``, the projected size of the full preset, the CPU milliseconds per sample (workers plus
the parent, from ``time.process_time``) with the rate they allow on 2 free cores, the per-sample CPU
breakdown per stage, and the load average at the start and the end.

    python benchmarks/generate.py --preset paper --out reports/benchmarks/generate.json
    python benchmarks/generate.py --preset paper --set generate.vehicles_per_km=20 generate.pedestrians_per_km=20 \
        --out reports/benchmarks/generate_traffic.json

``--set`` takes config overrides (as ``bevbench generate --set``). With traffic the report adds ``traffic``: the
simulation's seconds per route (it runs once over a route's whole drive, whatever its frame count) and its cost
per sample here and projected at the full preset's frames per route. ``--routes N`` renders only the first N
training routes (``--samples`` spread over them): ``--routes 2 --samples 4286`` renders the paper preset's mean
2,143 frames per route, so the simulation is paid over as many frames as in the real preset. ``--baseline``
first measures the same routes and samples without traffic (``vehicles_per_km = pedestrians_per_km = 0``) in
the same process and adds ``baseline`` and the rate ratio (this box is shared: compare within one report).

    python benchmarks/generate.py --preset paper --routes 2 --samples 4286 --baseline \
        --set generate.vehicles_per_km=20 generate.pedestrians_per_km=20 --out reports/benchmarks/generate_traffic.json
"""
from __future__ import annotations

import argparse
import json
import math
import os
import resource
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--out", required=True, help="JSON report path")
    ap.add_argument("--samples", type=int, default=540, help="frames to render (>= 500 for the issue's figure)")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--keep", default=None, help="keep the rendered dataset in this folder")
    ap.add_argument("--routes", type=int, default=0, help="render only the first N training routes (0: all)")
    ap.add_argument("--baseline", action="store_true", help="also measure without traffic, same process, first")
    ap.add_argument("--set", nargs="+", action="append", default=[], metavar="KEY=VALUE",
                    help="config overrides as for bevbench generate, e.g. --set generate.vehicles_per_km=20 generate.pedestrians_per_km=20")
    args = ap.parse_args(argv)

    from bevbench.config import parse_route_list, resolve
    from bevbench.data.format import atomic_write_json

    user = {}
    for item in (kv for group in args.set for kv in group):
        if "=" not in item:
            ap.error(f"--set needs KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        user[k] = v
    cfg0 = resolve(args.preset, user)
    train = parse_route_list(cfg0.generate.train)
    n_routes_preset = len(train)
    if args.routes:
        train = train[: args.routes]
        user = user | {"generate.train": ",".join(f"{t}:{r:02d}" for t, r in train)}
    report = {}
    if args.baseline:
        base = measure(args, user | {"generate.vehicles_per_km": "0", "generate.pedestrians_per_km": "0"}, cfg0, len(train),
                       n_routes_preset, keep=False)
        report = measure(args, user, cfg0, len(train), n_routes_preset)
        report["baseline"] = base
        if base["samples_per_s"] and report["samples_per_s"]:
            report["samples_per_s_ratio_to_baseline"] = round(report["samples_per_s"] / base["samples_per_s"], 3)
        report["cpu_ms_per_sample_ratio_to_baseline"] = round(report["cpu_ms_per_sample"] / base["cpu_ms_per_sample"], 3)
    else:
        report = measure(args, user, cfg0, len(train), n_routes_preset)
    atomic_write_json(args.out, report)
    print(json.dumps(report, indent=2))
    return 0


def measure(args, user: dict, cfg0, n_routes: int, n_routes_preset: int, keep: bool = True) -> dict:
    """One generate run of ``args.samples`` frames over ``n_routes`` training routes with ``user`` overrides
    (``keep``: into ``args.keep`` when given; the baseline always renders into a temporary folder)."""
    from bevbench.config import resolve
    from bevbench.data.generate import generate_dataset

    cap = math.ceil(args.samples / n_routes)
    overrides = user | {"generate.val": "", "generate.test": "", "generate.max_frames_per_route": cap}
    if args.workers:
        overrides["generate.workers"] = args.workers
    cfg = resolve(args.preset, overrides)
    load_start = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="bevbench-bench-") as tmp:
        out = Path(args.keep) if args.keep and keep else Path(tmp) / "ds"
        res = generate_dataset(cfg, out, progress=True)
    n = res["rendered_frames"]
    bytes_total = sum(s["bytes"] for s in res["summary"].values())
    frames_total = sum(s["frames"] for s in res["summary"].values())
    bps = bytes_total / max(frames_total, 1)
    paper_frames = cfg0.generate.frames_train + cfg0.generate.frames_val + cfg0.generate.frames_test
    self_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    child_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
    workers = cfg.generate.workers
    # CPU per sample: the workers' process_time over their chunks plus the parent's while they ran (with one
    # worker the parent renders in-process, and its CPU time already holds the rendering)
    cpu_total = res["parent_cpu_seconds"] + (res["cpu_seconds"] if workers > 1 else 0.0)
    cpu_ms = 1000.0 * cpu_total / max(n, 1)
    report = {
        "preset": args.preset,
        "overrides": user,
        "samples": n,
        "workers": workers,
        "cameras": [c.name for c in cfg.rig],
        "image_size": [cfg.rig[0].width, cfg.rig[0].height],
        "bev_size": [cfg.bev.height, cfg.bev.width],
        "samples_per_s": round(n / res["render_seconds"], 2) if res["render_seconds"] > 0 else None,
        "render_seconds": round(res["render_seconds"], 2),
        "setup_s": round(res["seconds"] - res["render_seconds"], 2),
        "peak_rss_mb": round(self_mb + (child_mb * workers if workers > 1 else 0.0), 1),
        "peak_rss_mb_main": round(self_mb, 1),
        "peak_rss_mb_worker": round(child_mb, 1),
        "bytes_per_sample": round(bps, 1),
        "projected_bytes_full_preset": int(bps * paper_frames),
        "projected_gb_full_preset": round(bps * paper_frames / 1e9, 3),
        "full_preset_frames": paper_frames,
        "per_sample_ms": {k: round(1000.0 * v / max(n, 1), 3) for k, v in sorted(res["timing"].items())},
        "cpu_ms_per_sample": round(cpu_ms, 2),
        "cpu_ms_per_sample_workers": round(1000.0 * res["cpu_seconds"] / max(n, 1), 2),
        "cpu_ms_per_sample_parent": round(1000.0 * res["parent_cpu_seconds"] / max(n, 1), 2),
        "samples_per_s_if_cpu_bound_on_2_free_cores": round(2000.0 / cpu_ms, 1) if cpu_ms > 0 else None,
        "per_sample_worker_ms_total": round(1000.0 * sum(res["timing"].values()) / max(n, 1), 3),
        "load_average_1m_at_start": round(load_start[0], 2),
        "load_average_1m_at_end": round(os.getloadavg()[0], 2),
        "cpu_count": os.cpu_count(),
        "note": "per_sample_ms are worker CPU ms per stage (time.process_time). samples_per_s is the wall rate: on this "
                "2-core machine shared with other jobs it is pessimistic whenever the load average exceeds 2; "
                "samples_per_s_if_cpu_bound_on_2_free_cores = 2000 / cpu_ms_per_sample. CPU times also grow somewhat "
                "under load (shared caches and cores)",
    }
    if "traffic" in res["timing"]:
        # the traffic of a route is simulated once over its whole drive, whatever its frame count: here over
        # `cap` frames, in the full preset over (its training frames / routes); project the per-sample cost there
        sim_s_per_route = res["timing"]["traffic"] / max(len(res["plan"]), 1)
        full_per_route = cfg0.generate.frames_train / max(n_routes_preset, 1)
        full_ms = 1000.0 * sim_s_per_route / full_per_route
        here_ms = 1000.0 * res["timing"]["traffic"] / max(n, 1)
        report["traffic"] = {
            "simulation_s_per_route": round(sim_s_per_route, 3),
            "frames_per_route_here": cap,
            "frames_per_route_full_preset": round(full_per_route, 1),
            "simulation_ms_per_sample_here": round(here_ms, 3),
            "simulation_ms_per_sample_full_preset": round(full_ms, 3),
            "samples_per_s_if_cpu_bound_on_2_free_cores_full_preset": round(2000.0 / max(cpu_ms - here_ms + full_ms, 1e-9), 1),
        }
    return report


if __name__ == "__main__":
    sys.exit(main())
