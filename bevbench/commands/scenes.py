"""``bevbench show-scenes --town Town02 --out FILE.png``: one pose of a town rendered clear, at night, in heavy
fog and in rain (the robustness benchmark's rendered scene shifts, ``generate.force_weather``), the rig's
cameras side by side."""
from __future__ import annotations

import argparse


def register(subparsers) -> None:
    p = subparsers.add_parser("show-scenes", help="one pose rendered clear, at night, in heavy fog and in rain (the scene shifts)",
                              description="Render one pose of a town with the preset's rig under the clear seeded weather "
                              "and under each scene shift's generate.force_weather (docs/robustness.md), one row per "
                              "scene and one column per camera.")
    p.add_argument("--town", default="Town02", help="embedded town (default Town02)")
    p.add_argument("--route", type=int, default=0, help="route id (default 0)")
    p.add_argument("--s", type=float, default=40.0, metavar="METRES", help="distance along the route of the pose (default 40)")
    p.add_argument("--preset", default="quick", help="preset giving the rig (default quick)")
    p.add_argument("--seed", type=int, default=0, help="weather seed (default 0)")
    p.add_argument("--out", required=True, help="output PNG")
    p.set_defaults(func=run)


def render_scenes(town_name: str, route_id: int, s_m: float, preset: str = "quick", seed: int = 0) -> dict[str, dict[str, "object"]]:
    """``{scene: {camera: RGB uint8 [H,W,3]}}`` for "clear" and every :data:`SCENE_SHIFTS` scene at one pose."""
    from bevbench.config import resolve
    from bevbench.render.conditions import SCENE_SHIFTS, conditions_for
    from bevbench.render.renderer import Renderer
    from bevbench.render.rig import build_rig
    from bevbench.towns import load_routes, load_town
    from bevbench.towns.routes import frame_pose

    cfg = resolve(preset)
    town = load_town(town_name, cfg=cfg.town)
    route = load_routes(town, None, [int(route_id)])[0]
    pose = frame_pose(route, float(s_m))
    renderer = Renderer(town, build_rig(cfg.rig, source="config rig"), parked_vehicles=cfg.generate.parked_vehicles)
    hidden = renderer.route_hidden(route.xy)
    out = {}
    for name, force in [("clear", ())] + list(SCENE_SHIFTS.items()):
        cond = conditions_for(seed, town_name, int(route_id), 0, force=force)
        out[name] = renderer.render(pose, cond, hidden=hidden)
    return out


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    import cv2
    import numpy as np

    from bevbench.render.conditions import SCENE_SHIFTS

    scenes = render_scenes(args.town, args.route, args.s, args.preset, args.seed)
    rows = []
    for name, images in scenes.items():
        tiles = []
        for cam, img in images.items():
            tile = cv2.copyMakeBorder(img, 14, 2, 2, 2, cv2.BORDER_CONSTANT, value=(255, 255, 255))  # [H+16,W+4,3]
            label = f"{name} / {cam}" + (f"   ({', '.join(SCENE_SHIFTS[name])})" if name in SCENE_SHIFTS and cam == next(iter(images)) else "")
            cv2.putText(tile, label, (3, 11), cv2.FONT_HERSHEY_SIMPLEX, 0.33, (0, 0, 0), 1, cv2.LINE_AA)
            tiles.append(tile)
        rows.append(np.concatenate(tiles, axis=1))  # [H+16, n*(W+4), 3]
    figure = np.concatenate(rows, axis=0)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), cv2.cvtColor(figure, cv2.COLOR_RGB2BGR))
    print(f"wrote {out} ({', '.join(scenes)} x {', '.join(next(iter(scenes.values())))})")
    return 0
