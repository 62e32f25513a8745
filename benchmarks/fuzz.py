"""Mutation fuzzing of the dataset readers: mutated annotation files in, one JSON summary line out.

    python benchmarks/fuzz.py --count 5000 --seconds 300

Runs the campaign of `tests/support/fuzz_campaign.py`: every mutated input must either parse to
valid records or raise a one-line InputError naming the mutated file; anything else (another
exception, an invalid record, a hang) is a failure, and the exit status is 1 when there are
failures or fewer than --count inputs ran in --seconds.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from support.fuzz_campaign import run  # noqa: E402


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=5000, help="mutated inputs to run")
    parser.add_argument("--seconds", type=float, default=300.0, help="time budget for the whole run")
    parser.add_argument("--seed", type=int, default=0, help="base seed; input i uses seed*1000003+i")
    parser.add_argument("--formats", default="jaad,stip,pie", help="comma-separated datasets to fuzz")
    parser.add_argument("--timeout", type=float, default=10.0, help="seconds one reader call may take")
    return parser.parse_args(argv)


def main(args: argparse.Namespace) -> int:
    formats = tuple(name for name in args.formats.split(",") if name)
    summary = run(args.count, args.seconds, args.seed, formats, args.timeout)
    print(json.dumps(summary))
    return 0 if summary["failures"] == 0 and summary["tried"] >= args.count else 1


if __name__ == "__main__":
    sys.exit(main(parse_args()))
