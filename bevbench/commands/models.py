"""``bevbench models``: the registered models (bevbench/models/registry.py), their options and defaults."""
from __future__ import annotations

import argparse


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "models",
        help="list the registered models (the names train --model, sweep grids and reports take) and their options",
        description="Every model registered in bevbench/models/ (one file each, registered by name): its name, what "
        "it is, and its own config section model.<name>.<key> with the defaults and the values of --preset. "
        "Set any of them with --set model.<name>.<key>=VALUE.",
    )
    p.add_argument("--preset", default="paper", help="show the option values of this preset (default: paper)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from bevbench.config import resolve
    from bevbench.models import registry

    cfg = resolve(args.preset)
    print(f"models (preset {args.preset}; common keys: model.backbone={cfg.model.backbone}, "
          f"model.pretrained={cfg.model.pretrained}):")
    for spec in registry.specs():
        print(f"\n  {spec.name}: {spec.summary}")
        options = getattr(cfg.model, spec.name)
        for f in dataclasses.fields(options):
            print(f"    model.{spec.name}.{f.name} = {getattr(options, f.name)!r}")
    return 0
