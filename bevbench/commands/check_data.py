"""``bevbench check-data DIR``: validate a dataset folder; names every bad file; exit 0 only when clean."""
from __future__ import annotations

import argparse
import sys


def register(subparsers) -> None:
    p = subparsers.add_parser("check-data", help="validate a dataset folder (missing/truncated/corrupt/changed files, calibration, index counts)")
    p.add_argument("dir", help="dataset folder")
    p.add_argument("--no-decode", action="store_true", help="skip decoding images (faster; still checks presence and end markers)")
    p.add_argument("--no-verify", action="store_true", help="skip the checksums (checksums.csv: files whose bytes changed since they were written)")
    p.add_argument("--add-checksums", action="store_true",
                   help="record checksums for the routes that have none (a dataset written before they existed), from the files as "
                        "they are now; each such route is checked first and one with problems is left alone")
    p.add_argument("--max-report", type=int, default=0, help="print at most this many problems (0: all)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from bevbench.data.check import add_checksums, check_dataset

    if args.add_checksums:
        sealed, problems = add_checksums(args.dir, progress=not args.quiet)
        _print_problems(problems, args.max_report)
        print(f"{args.dir}: checksums recorded for {len(sealed)} route(s)" + (f"; {len(problems)} problem(s), those routes left alone" if problems else ""),
              file=sys.stdout if not problems else sys.stderr)
        return 0 if not problems else 1
    problems, counts = check_dataset(args.dir, decode=not args.no_decode, verify=not args.no_verify, progress=not args.quiet)
    _print_problems(problems, args.max_report)
    status = "clean" if not problems else f"{len(problems)} problem(s)"
    print(f"{args.dir}: {counts['routes']} routes, {counts['frames']:,} frames, {counts['files']:,} files: {status}",
          file=sys.stdout if not problems else sys.stderr)
    if not args.no_verify:
        print(f"  checksums: {checksum_note(counts)}", file=sys.stdout if not problems else sys.stderr)
    return 0 if not problems else 1


def checksum_note(counts: dict[str, int]) -> str:
    """One line on what the checksums covered (and which routes carry none)."""
    with_, without = counts["routes_with_checksums"], counts["routes_without_checksums"]
    verified = f"{counts['verified_files']:,} files verified"
    if without == 0:
        return verified
    hint = "content not verified; written before checksums existed (bevbench check-data --add-checksums records them)"
    if with_ == 0:
        return f"none: this dataset carries no checksums, {hint}"
    return f"{verified}; {without} of {with_ + without} routes carry no checksums ({hint})"


def _print_problems(problems, max_report: int) -> None:
    shown = problems if max_report <= 0 else problems[:max_report]
    for p in shown:
        print(f"BAD {p}")
    if len(shown) < len(problems):
        print(f"... and {len(problems) - len(shown)} more")
