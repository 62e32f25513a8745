"""JAAD annotations -> geometry cache -> one training run per protocol -> val metrics as JSON and Markdown.

Runs the same `stipgraph` commands the README shows, one after another, and collects the
val figures so docs/val_results.md can be regenerated with one command each (`--recipe paper`: the
paper's network as published and the config defaults, as these figures were made):

    .venv/bin/python benchmarks/jaad_val.py --out out/jaad_val
    .venv/bin/python benchmarks/jaad_val.py --out out/jaad_val --suite all --keep

Without `--root` it reads the JAAD annotations bundled with the package (the 206 default train
and val videos); `--root DIR` reads a JAAD clone instead.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

PROTOCOL_ARGS = {
    "paper_h30": ["--protocol", "paper", "--horizon", "30"],
    "paper_h90": ["--protocol", "paper", "--horizon", "90"],
    "benchmark_beh": ["--protocol", "benchmark", "--subset", "beh"],
    "benchmark_all": ["--protocol", "benchmark", "--subset", "all"],
}
BASELINES = ("concat", "gru_boxes", "cnn1d", "constant_velocity", "boosted", "boosted_switching")
ABLATIONS = {
    "layers0": ["--graph-layers", "0"],
    "layers1": ["--graph-layers", "1"],
    "layers3": ["--graph-layers", "3"],
    "separate_weights": ["--set", "shared_graph_weights=false"],
    "adjacency_none": ["--adjacency-norm", "none"],
    "fully_connected": ["--set", "graph_type=fully_connected"],
    "no_temporal": ["--set", "temporal=false"],
    "no_pedestrian_gru": ["--set", "pedestrian_gru=false"],
    "context_gru": ["--set", "context_gru=true"],
    "pedestrian_only": ["--features", "pedestrian_only"],
    "with_object_class": ["--features", "with_object_class"],
    "no_aux": ["--set", "aux_weight=0"],
    "box_motion": ["--set", "box_motion=true"],
    "switching_head": ["--set", "future_head=switching"],
}
BASELINE_RUNS = {f"{protocol}_{model}": [*args, "--model", model]
                 for protocol, args in PROTOCOL_ARGS.items() if protocol != "paper_h90" for model in BASELINES}
BASELINE_RUNS.update({f"paper_h90_{model}": [*PROTOCOL_ARGS["paper_h90"], "--model", model]
                      for model in ("boosted", "boosted_switching")})
RUNS: dict[str, list[str]] = {**PROTOCOL_ARGS, **BASELINE_RUNS}
RUNS["paper_h30_graph_init_concat"] = [*PROTOCOL_ARGS["paper_h30"], "--init", "{out}/paper_h30_concat"]
RUNS.update({f"paper_h30_{name}": [*PROTOCOL_ARGS["paper_h30"], *args] for name, args in ABLATIONS.items()})
RUNS["location_h30"] = ["--model", "location", "--horizon", "30"]
"""Train options of every named run; `{out}` is the output folder (the recipe run needs the concat run first)."""
ENSEMBLES = {f"{protocol}_ensemble": [protocol, f"{protocol}_boosted_switching"] for protocol in PROTOCOL_ARGS}
"""`stipgraph ensemble` of the graph model and boosted_switching, per protocol (members run first)."""
SUITES = {
    "protocols": list(PROTOCOL_ARGS),
    "models": [*BASELINE_RUNS, "paper_h30_graph_init_concat", "location_h30", *ENSEMBLES],
    "ablations": [f"paper_h30_{name}" for name in ABLATIONS],
}
SUITES["all"] = [name for suite in ("protocols", "models", "ablations") for name in SUITES[suite]]
COLUMNS = ("samples", "accuracy_mean", "accuracy_last", "auc", "auc_benchmark", "f1", "precision", "recall", "ece")


def stipgraph(*args: str) -> None:
    """Run one stipgraph command, failing loudly."""
    command = [str(Path(sys.executable).with_name("stipgraph")), *args]
    print("$ stipgraph " + " ".join(args), file=sys.stderr, flush=True)
    subprocess.run(command, check=True)


def markdown(results: dict[str, dict], commands: dict[str, str] | None = None) -> str:
    """One table row per run (its train options in the last column), the onset subset's AUC where there is one."""
    head = "| run | " + " | ".join(COLUMNS) + " | onset auc | train options |"
    rule = "|" + "---|" * (len(COLUMNS) + 3)
    rows = [head, rule]
    for name, metrics in results.items():
        cells = []
        for key in COLUMNS:
            value = metrics.get(key)
            cells.append(f"{value:.4f}" if isinstance(value, float) else "-" if value is None else str(value))
        onset = metrics.get("onset") or {}
        onset_auc = onset.get("auc")
        cells.append(f"{onset_auc:.4f}" if isinstance(onset_auc, float) else "-")
        cells.append(f"`{(commands or {}).get(name, '')}`")
        rows.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=None,
                        help="JAAD root with annotation folders and split_ids [default: the bundled annotations]")
    parser.add_argument("--out", type=Path, default=Path("out/jaad_val"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--suite", choices=list(SUITES), default="protocols",
                        help="protocols: the graph model under each protocol; models: baselines, the concat->graph "
                             "recipe and the location model; ablations: the paper's switches; all")
    parser.add_argument("--runs", nargs="*", default=None, choices=list(RUNS) + list(ENSEMBLES),
                        help="these runs instead of a suite")
    parser.add_argument("--keep", action="store_true", help="reuse the val JSON of runs already done in --out")
    parser.add_argument("--extra", nargs=argparse.REMAINDER, default=[], help="extra options for every train")
    args = parser.parse_args()

    args.out.mkdir(parents=True, exist_ok=True)
    cache = args.out / "jaad_geometry.h5"
    started = time.perf_counter()
    source = ["--root", str(args.root)] if args.root is not None else ["--sample"]
    stipgraph("features", "--dataset", "jaad", *source, "--out", str(cache), "--no-progress")
    results: dict[str, dict] = {}
    seconds: dict[str, float] = {}
    commands: dict[str, str] = {}
    for name in args.runs or SUITES[args.suite]:
        run_dir = args.out / name
        json_out = args.out / f"{name}.val.json"
        if name in ENSEMBLES:
            commands[name] = "stipgraph ensemble " + " ".join(f"--checkpoint runs/{m}" for m in ENSEMBLES[name])
            if not (json_out.exists() and args.keep):
                stipgraph("ensemble", "--cache", str(cache), "--split", "val", "--json", str(json_out),
                          *[part for m in ENSEMBLES[name] for part in ("--checkpoint", str(args.out / m))])
            results[name] = json.loads(json_out.read_text())
            continue
        options = [option.format(out=args.out) for option in RUNS[name]]
        commands[name] = " ".join(RUNS[name]).replace("{out}/", "runs/")
        if json_out.exists() and args.keep:
            results[name] = json.loads(json_out.read_text())
            continue
        begin = time.perf_counter()
        stipgraph("train", "--cache", str(cache), "--out", str(run_dir), "--seed", str(args.seed), "--recipe", "paper",
                  *options,
                  *args.extra)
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
    summary["commands"] = commands
    print(json.dumps(summary, indent=2))
    table = markdown(results, commands)
    (args.out / f"summary_{args.suite if not args.runs else 'runs'}.md").write_text(table + "\n")
    print(table)


if __name__ == "__main__":
    main()
