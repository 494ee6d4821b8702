"""``bevbench weights list|export``: which backbones have packaged ImageNet weights; write a weights file.

``export NAME --out FILE`` is how a machine without a model hub gets ImageNet weights for a backbone that has no
pip wheel (``efficientnet_b4``): run it where the hub is reachable, copy FILE over, set ``model.pretrained=FILE``.
"""
from __future__ import annotations

import argparse


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "weights",
        help="backbone ImageNet weights: list the packaged ones, export a timm state dict for model.pretrained=PATH",
        description="model.pretrained = none | imagenet | PATH. `imagenet` uses Google's EfficientNet-Lite0/1/2 "
        "weights from their pip wheels (mapped onto timm, cached under $BEVBENCH_CACHE/weights or "
        "~/.cache/bevbench/weights), else timm's hub weights (Hugging Face cache, download when online).",
    )
    sub = p.add_subparsers(dest="weights_command", metavar="ACTION", required=True)
    ls = sub.add_parser("list", help="backbones with packaged ImageNet weights: pip package, installed, cached")
    ls.set_defaults(func=_list)
    ex = sub.add_parser("export", help="save a backbone's full timm state dict with its ImageNet weights (prints sha256)")
    ex.add_argument("name", help="timm backbone name, e.g. efficientnet_b4 or tf_efficientnet_lite0")
    ex.add_argument("--out", required=True, help="output file (.safetensors, else torch.save format)")
    ex.add_argument("--pretrained", default="imagenet", help="weights to export (default: imagenet; or a PATH to re-check and convert)")
    ex.set_defaults(func=_export)


def _list(args: argparse.Namespace) -> int:
    """Handler: one row per packaged backbone. Returns 0."""
    from rich.console import Console
    from rich.table import Table

    from bevbench.models.packaged import PACKAGED, cache_dir, cached_entry
    from bevbench.models.pretrained import hf_cache_dir, hf_offline

    table = Table(title="packaged ImageNet weights (model.pretrained=imagenet)")
    for col in ("backbone", "pip package", "installed", "cached (sha256)"):
        table.add_column(col)
    for name, pkg in PACKAGED.items():
        version = pkg.version()
        cached = "-"
        if version:
            try:
                hit = cached_entry(pkg, pkg.source_file())
            except Exception:  # noqa: BLE001 - a broken install shows as not cached; build_backbone says why
                hit = None
            cached = f"yes ({hit[1][:12]})" if hit else "no (mapped on first use)"
        table.add_row(name, pkg.package, version or "no", cached)
    console = Console()
    console.print(table)
    console.print(f"cache: {cache_dir()}")
    console.print(f"other timm backbones: timm's hub weights from {hf_cache_dir()} (HF_HUB_OFFLINE="
                  f"{'1' if hf_offline() else '0'}), or model.pretrained=PATH from `bevbench weights export`")
    return 0


def _export(args: argparse.Namespace) -> int:
    """Handler: export and print the file's sha256. Returns 0."""
    from bevbench.models.pretrained import export_weights

    used, written = export_weights(args.name, args.out, args.pretrained)
    print(f"wrote {written.path}  ({args.name}, from {used.source})")
    print(f"sha256 {written.sha256}")
    return 0
