"""``python -m benchmarks``: flags → :func:`benchmarks.suite.main` (see ``--help``)."""

from __future__ import annotations

import argparse

from benchmarks import suite


def main() -> None:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks", description="gesture-jax benchmarks → one JSON object"
    )
    parser.add_argument("--quick", action="store_true", help="CI-sized run of the same code")
    parser.add_argument("--out", default=None, help="also write the JSON here")
    parser.add_argument(
        "--only",
        default=None,
        help=f"comma-separated sections (default all: {','.join(suite.SECTIONS)})",
    )
    parser.add_argument("--steps", type=int, default=None, help="training batches per timed epoch")
    parser.add_argument("--reps", type=int, default=None, help="timed training epochs per side")
    parser.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        suite.worker_main(args.worker)
        return
    only = args.only.split(",") if args.only else None
    unknown = sorted(set(only or ()) - set(suite.SECTIONS))
    if unknown:
        parser.error(f"unknown sections {unknown}; valid: {', '.join(suite.SECTIONS)}")
    overrides = {k: v for k, v in (("steps", args.steps), ("reps", args.reps)) if v is not None}
    if any(v < 1 for v in overrides.values()):
        parser.error("--steps and --reps must be at least 1")
    suite.main(quick=args.quick, out=args.out, only=only, sizes=overrides)


if __name__ == "__main__":
    main()
