"""``bevbench`` console script: parses flags, calls the library, turns user errors into one line + exit 2."""
from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
import sys

from bevbench.errors import BevbenchError


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with every subcommand found in ``bevbench.commands``."""
    import bevbench.commands as commands

    parser = argparse.ArgumentParser(
        prog="bevbench",
        description="Camera-to-BEV benchmark suite: towns, rendering, datasets, CVT/UNet training, sweeps, reports.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"bevbench.commands.{info.name}")
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point. Returns the exit code (0 ok, 1 a check failed, 2 bad input)."""
    # MLflow prints a download bar per artifact otherwise (evaluate, report, resume); Rich bars show progress
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        from bevbench.console import quiet_console

        with quiet_console(verbose=getattr(args, "verbose", True)):  # only the commands with --verbose are quietened
            code = args.func(args)
    except BevbenchError as exc:
        print(f"bevbench {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"bevbench {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(code or 0)


if __name__ == "__main__":
    sys.exit(main())
