"""JAAD annotations -> geometry cache -> one training run per protocol -> val metrics as JSON and Markdown.

Runs the same `stipgraph` commands the README shows, one after another, and collects the
val figures so the README's table can be regenerated with one command:

    .venv/bin/python benchmarks/jaad_val.py --root ../shared/data/jaad --out out/jaad_val
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

RUNS = {
    "paper_h30": ["--protocol", "paper", "--horizon", "30"],
    "paper_h90": ["--protocol", "paper", "--horizon", "90"],
    "benchmark_beh": ["--protocol", "benchmark", "--subset", "beh"],
    "benchmark_all": ["--protocol", "benchmark", "--subset", "all"],
}
COLUMNS = ("samples", "accuracy_mean", "accuracy_last", "auc", "auc_benchmark", "f1", "precision", "recall", "ece")


def stipgraph(*args: str) -> None:
    """Run one stipgraph command, failing loudly."""
    command = [str(Path(sys.executable).with_name("stipgraph")), *args]
    print("$ stipgraph " + " ".join(args), file=sys.stderr, flush=True)
    subprocess.run(command, check=True)


def markdown(results: dict[str, dict]) -> str:
    """One table row per run, then the onset subset where the protocol has one."""
    head = "| run | " + " | ".join(COLUMNS) + " | onset auc |"
    rule = "|" + "---|" * (len(COLUMNS) + 2)
    rows = [head, rule]
    for name, metrics in results.items():
        cells = []
        for key in COLUMNS:
            value = metrics.get(key)
            cells.append(f"{value:.4f}" if isinstance(value, float) else str(value))
        onset = metrics.get("onset") or {}
        onset_auc = onset.get("auc")
        cells.append(f"{onset_auc:.4f}" if isinstance(onset_auc, float) else "-")
        rows.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, required=True, help="JAAD root with annotation folders and split_ids")
    parser.add_argument("--out", type=Path, default=Path("out/jaad_val"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--runs", nargs="*", default=list(RUNS), choices=list(RUNS))
    parser.add_argument("--extra", nargs=argparse.REMAINDER, default=[], help="extra options for every train")
    args = parser.parse_args()

    args.out.mkdir(parents=True, exist_ok=True)
    cache = args.out / "jaad_geometry.h5"
    started = time.perf_counter()
    stipgraph("features", "--dataset", "jaad", "--root", str(args.root), "--out", str(cache), "--no-progress")
    results: dict[str, dict] = {}
    seconds: dict[str, float] = {}
    for name in args.runs:
        run_dir = args.out / name
        begin = time.perf_counter()
        stipgraph("train", "--cache", str(cache), "--out", str(run_dir), "--seed", str(args.seed), *RUNS[name],
                  *args.extra)
        json_out = args.out / f"{name}.val.json"
        stipgraph("eval", "--cache", str(cache), "--checkpoint", str(run_dir), "--split", "val",
                  "--json", str(json_out))
        seconds[name] = round(time.perf_counter() - begin, 1)
        results[name] = json.loads(json_out.read_text())
    summary = {
        "seed": args.seed,
        "seconds": seconds,
        "total_seconds": round(time.perf_counter() - started, 1),
        "val": {name: {key: metrics.get(key) for key in COLUMNS} | {"onset_auc": (metrics.get("onset") or {}).get("auc")}
                for name, metrics in results.items()},
    }
    print(json.dumps(summary, indent=2))
    (args.out / "summary.md").write_text(markdown(results) + "\n")
    print(markdown(results))


if __name__ == "__main__":
    main()
