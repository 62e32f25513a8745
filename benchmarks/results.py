"""The bundled JAAD annotations -> a geometry cache -> grouped 5-fold cross-validation of every model under
every protocol -> docs/results.md, its figures (docs/figures/) and the README's headline table.

    make results                                   # = .venv/bin/python benchmarks/results.py
    .venv/bin/python benchmarks/results.py --out out/results --docs docs --readme README.md

Every figure is out of fold: each window is scored by a model that never saw its video (`stipgraph cv`,
train and val videos pooled, the test split never read), with a 95% interval from a bootstrap over
videos, and the graph model's paired difference from each model (`stipgraph compare`). Resumable: a
finished cross-validation keeps its JSON and is not run again, and a killed one resumes at its next
unfinished fold; rerun the same command. `--reduced` runs a small version on a
given cache (the test of this script).
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import os
import re
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))  # beside the script: its helpers
from machine import cpu_model  # noqa: E402

from stipgraph.graphmodel.experiments import compare  # noqa: E402
from stipgraph.graphmodel.experiments.cv import POOLED_FILE  # noqa: E402
from stipgraph.graphmodel.settings.recipes import RECIPES  # noqa: E402


def recipe_options(model: str, family: str) -> list[str]:
    """`--model M` and the settings of M's default recipe (`--recipe cv`) for a protocol family, spelled out as
    command-line options, so each row of docs/results.md shows what it ran (the recipe would fill them anyway)."""
    options = ["--model", model]
    for name, setting in RECIPES["cv"][model][family].items():
        text = str(setting).lower() if isinstance(setting, bool) else str(setting)
        options += ["--epochs", text] if name == "epochs" else ["--set", f"{name}={text}"]
    return options


GRAPH_PAPER = recipe_options("graph", "paper")
"""The graph model under the paper protocol as chosen by CV: the two-state (switching) head trained branch by
branch, ego-compensated and box motion, the pedestrian's own state beside the graph's, neighbourhood dropout,
a smaller, more regularised network."""
GRAPH_BENCHMARK = recipe_options("graph", "benchmark")
"""The graph model under the benchmark protocol as chosen by CV: the paper's network with box and ego motion."""
PROTOCOLS = {
    "paper_h30": ["--protocol", "paper", "--horizon", "30"],
    "paper_h90": ["--protocol", "paper", "--horizon", "90"],
    "benchmark_beh": ["--protocol", "benchmark", "--subset", "beh"],
    "benchmark_all": ["--protocol", "benchmark", "--subset", "all"],
}
GRAPH = {"paper": GRAPH_PAPER, "benchmark": GRAPH_BENCHMARK}
MODELS = {
    "graph": GRAPH,
    "boosted_switching": ["--model", "boosted_switching"],
    "boosted": ["--model", "boosted"],
    "concat": ["--model", "concat", "--epochs", "6"],
}
ORIENTATION = ["--appearance", "orientation", "--hide-appearance"]
"""The appearance rows' extra options: annotated body orientation (JAAD's pose flags, a pose estimator's
stand-in) beside the boxes, every fold also scored with it hidden."""
APPEARANCE_MODELS = ("graph", "boosted_switching")
"""The models run with orientation too, each beside itself without it and the two beside each other."""
EXTRA = {"paper_h60_graph": ["--protocol", "paper", "--horizon", "60", *GRAPH_PAPER],
         "paper_h30_graph_paper_recipe": ["--protocol", "paper", "--horizon", "30", "--model", "graph", "--recipe",
                                          "paper", "--epochs", "6"]}
"""Runs beyond the headline table: the graph model at 60 frames, for the accuracy-per-future-frame figure, and
the paper's own network (6 epochs) beside the recipe."""
TITLES = {"paper_h30": "Paper protocol, observe 30 frames, predict 30", "paper_h60": "observe 30, predict 60",
          "paper_h90": "Paper protocol, observe 30 frames, predict 90", "benchmark_beh": "Benchmark protocol, JAAD_beh",
          "benchmark_all": "Benchmark protocol, JAAD_all"}
SHORT_TITLES = {"paper_h30": "paper, predict 30", "paper_h90": "paper, predict 90", "benchmark_beh": "JAAD_beh",
                "benchmark_all": "JAAD_all"}
"""The protocols' names in the README's orientation table, which is wide enough without the long ones."""
HEADLINE = {"paper_h30": ("accuracy_mean", "auc", "onset.auc"), "paper_h90": ("accuracy_mean", "auc", "onset.auc"),
            "benchmark_beh": ("accuracy", "auc_benchmark", "f1"),
            "benchmark_all": ("accuracy", "auc_benchmark", "f1")}
"""The figures of each protocol the headline table shows (the ones the project's targets name)."""
NAMES = {"accuracy_mean": "accuracy (mean over future frames)", "auc": "AUC", "onset.auc": "onset AUC",
         "auc_benchmark": "AUC (benchmark)", "f1": "F1", "accuracy": "accuracy"}
SHORT_NAMES = {**NAMES, "accuracy_mean": "accuracy_mean"}
"""The figures' names in the README's orientation table."""
COLUMNS = ("accuracy_mean", "accuracy_last", "auc", "auc_benchmark", "f1", "precision", "recall", "ece")
README_START, README_END = "<!-- results:start -->", "<!-- results:end -->"
LONGEST_FIRST = ("benchmark_all_graph", "benchmark_all_graph_orientation", "paper_h30_boosted_switching",
                 "paper_h90_boosted_switching", "paper_h30_boosted_switching_orientation",
                 "paper_h90_boosted_switching_orientation", "benchmark_all_concat", "benchmark_all_boosted_switching",
                 "benchmark_all_boosted_switching_orientation")
"""The cross-validations that took longest (JAAD_all's graph model alone about a sixth of the whole), started
first so that the jobs finish close together; the rest follow in table order."""


def stipgraph(*args: str) -> None:
    """Run one stipgraph command, failing loudly."""
    print("$ stipgraph " + " ".join(args), file=sys.stderr, flush=True)
    env = {"OMP_WAIT_POLICY": "PASSIVE", **os.environ}  # idle torch threads sleep rather than spin on shared cores
    subprocess.run([sys.executable, "-m", "stipgraph", *args], check=True, env=env)


def finished(path: Path) -> bool:
    """A cross-validation's JSON and its pooled.npz are there (a cv from before cv wrote pooled.npz reruns, which
    only rescores its finished folds)."""
    return path.exists() and path.with_suffix(".folds").joinpath(POOLED_FILE).exists()


def runs(reduced: bool) -> dict[str, list[str]]:
    """Run name -> `stipgraph cv` options."""
    if reduced:
        small = ["--protocol", "paper", "--obs", "10", "--horizon", "6"]
        graph = [*small, "--model", "graph", "--epochs", "1", "--set", "hidden_size=16", "--set", "ego_motion=true",
                 "--set", "pedestrian_skip=true"]
        return {"paper_h30_graph": graph, "paper_h30_boosted": [*small, "--model", "boosted"],
                "paper_h30_graph_orientation": [*graph, *ORIENTATION]}
    table = {f"{protocol}_{model}": [*args, *_recipe(MODELS[model], protocol)] for protocol, args in PROTOCOLS.items()
             for model in MODELS}
    oriented = {f"{protocol}_{model}_orientation": [*args, *_recipe(MODELS[model], protocol), *ORIENTATION]
                for protocol, args in PROTOCOLS.items() for model in APPEARANCE_MODELS}
    return {**table, **oriented, **EXTRA}


def _recipe(options: list[str] | dict[str, list[str]], protocol: str) -> list[str]:
    """A model's options, or its options for this protocol's family (paper or benchmark)."""
    return options[protocol.split("_")[0]] if isinstance(options, dict) else options


def value(result: dict[str, Any], key: str) -> tuple[float | None, list[float] | None]:
    """(pooled out-of-fold value, 95% interval) of a metric key, `onset.auc` style for a subset's."""
    return compare.lookup(result["value"], key), (compare.lookup(result["metrics"], key) or {}).get("ci95")


def cell(result: dict[str, Any], key: str) -> str:
    point, band = value(result, key)
    if point is None:
        return "-"
    return f"{point:.3f} [{band[0]:.3f}, {band[1]:.3f}]" if band else f"{point:.3f}"


def best_model(results: dict[str, dict[str, Any]], protocol: str, key: str) -> str | None:
    """The model with the highest pooled out-of-fold `key` under `protocol`."""
    scored = {name.removeprefix(protocol + "_"): value(result, key)[0] for name, result in results.items()
              if name.startswith(protocol + "_") and name.removeprefix(protocol + "_") in MODELS}
    scored = {name: score for name, score in scored.items() if score is not None}
    return max(scored, key=scored.get) if scored else None


def protocol_of(name: str) -> str:
    """The headline protocol of a run name (`paper_h30_boosted_switching` -> `paper_h30`)."""
    return next(protocol for protocol in HEADLINE if name.startswith(protocol + "_"))


def paired_differences(results: dict[str, dict[str, Any]], folder: Path, draws: int) -> dict[str, dict[str, Any]]:
    """`<protocol>_<model>` -> the paired comparison graph - model (`stipgraph compare`) of each protocol's
    other models, on the same bootstrap draws of videos."""
    found = {}
    for protocol in HEADLINE:
        if f"{protocol}_graph" not in results:
            continue
        graph = compare.load_pooled(folder / "cv" / f"{protocol}_graph.json")
        for model in MODELS:
            if model != "graph" and f"{protocol}_{model}" in results:
                other = compare.load_pooled(folder / "cv" / f"{protocol}_{model}.json")
                found[f"{protocol}_{model}"] = compare.paired(graph, other, draws=draws)
    return found


def orientation_pairs(results: dict[str, dict[str, Any]], folder: Path, draws: int) -> dict[str, dict[str, Any]]:
    """`<protocol>_<model>_orientation` -> that model with orientation minus itself without (paired), and
    `<protocol>_graph_orientation-boosted_switching_orientation` -> the graph model minus boosted_switching,
    both with orientation."""
    found = {}

    def load(name: str) -> Any:
        return compare.load_pooled(folder / "cv" / f"{name}.json")

    for protocol in HEADLINE:
        for model in APPEARANCE_MODELS:
            name = f"{protocol}_{model}_orientation"
            if name in results and f"{protocol}_{model}" in results:
                found[name] = compare.paired(load(name), load(f"{protocol}_{model}"), draws=draws)
        graph, other = f"{protocol}_graph_orientation", f"{protocol}_boosted_switching_orientation"
        if graph in results and other in results:
            found[f"{graph}-boosted_switching_orientation"] = compare.paired(load(graph), load(other), draws=draws)
    return found


def hidden_cell(result: dict[str, Any], key: str) -> str:
    """A row's pooled figure with the appearance flags hidden at scoring (`cv --hide-appearance`), no interval."""
    point = value(result["hidden"], key)[0] if result.get("hidden") else None
    return "-" if point is None else f"{point:.3f}"


def orientation_table(results: dict[str, dict[str, Any]], pairs: dict[str, dict[str, Any]]) -> str:
    """The README's second table: each protocol's graph model and boosted_switching with annotated body
    orientation, the paired gain over the same model without it, the graph model's lead over boosted_switching
    with the same inputs, and the graph row's figure with orientation hidden at scoring."""
    lines: list[str] = []
    for family in ("paper", "benchmark"):
        protocols = [protocol for protocol in HEADLINE if protocol.startswith(family)]
        keys = HEADLINE[protocols[0]]
        middle = NAMES.get(keys[1], keys[1])
        rows = []
        for protocol in protocols:
            for model in APPEARANCE_MODELS:
                result = results.get(f"{protocol}_{model}_orientation")
                if result is None:
                    continue
                gain = difference_cell(pairs.get(f"{protocol}_{model}_orientation"), keys[1])
                lead = (difference_cell(pairs.get(f"{protocol}_graph_orientation-boosted_switching_orientation"),
                                        keys[1]) if model == "graph" else "")
                rows.append(f"| {SHORT_TITLES[protocol]} | {model} | " + " | ".join(cell(result, key) for key in keys)
                            + f" | {gain} | {lead} | {hidden_cell(result, keys[0])} |")
        if rows:
            lines += ["", "| protocol | model + orientation | " + " | ".join(SHORT_NAMES.get(key, key) for key in keys)
                      + f" | with - without, {middle} | graph - boosted_switching, {middle} | "
                      f"{SHORT_NAMES.get(keys[0], keys[0])}, orientation hidden |",
                      "|---|---|" + "---|" * (len(keys) + 3), *rows]
    if not lines:
        return ""
    return ("With annotated body orientation (`--appearance orientation`, a pose estimator's stand-in); the "
            "differences paired as above, the last column with orientation hidden at scoring:\n\n"
            + "\n".join(lines).strip())


def difference_cell(comparison: dict[str, Any] | None, key: str) -> str:
    """graph - model of `key`: the pooled difference and its paired interval, bold where the interval excludes 0."""
    if comparison is None:
        return "-"
    band, point = compare.lookup(comparison["difference"], key), compare.lookup(comparison["value"], key)
    if band is None or point is None:
        return "-"
    text = f"{point:+.3f} [{band['ci95'][0]:+.3f}, {band['ci95'][1]:+.3f}]"
    return f"**{text}**" if compare.verdict(band) != "none" else text


def headline(results: dict[str, dict[str, Any]], pairs: dict[str, dict[str, Any]]) -> str:
    """The README tables: per protocol family, each protocol and model with its headline figures and intervals;
    the best model of each protocol by CV (on the middle figure, the AUC) in bold, and
    the graph model's paired difference from each model on that figure."""
    lines: list[str] = []
    for family in ("paper", "benchmark"):
        protocols = [protocol for protocol in HEADLINE if protocol.startswith(family)]
        keys = HEADLINE[protocols[0]]
        names = [NAMES.get(key, key) for key in keys]
        lines += ["", "| protocol | model | " + " | ".join(names) + f" | graph - model, {NAMES.get(keys[1], keys[1])}"
                  " (paired) |", "|---|---|" + "---|" * (len(keys) + 1)]
        for protocol in protocols:
            best = best_model(results, protocol, keys[1])
            for model in MODELS:
                result = results.get(f"{protocol}_{model}")
                if result is not None:
                    name = f"**{model}**" if model == best else model
                    paired_cell = "" if model == "graph" else difference_cell(pairs.get(f"{protocol}_{model}"), keys[1])
                    lines.append(f"| {TITLES[protocol]} | {name} | " + " | ".join(cell(result, key) for key in keys)
                                 + f" | {paired_cell} |")
    bests = [f"{TITLES[protocol]}: **{best_model(results, protocol, keys[1])}**" for protocol, keys in HEADLINE.items()
             if best_model(results, protocol, keys[1])]
    lines += ["", "Best by CV (the highest pooled out-of-fold AUC; under the benchmark protocol its AUC, the balanced "
                  "accuracy): " + "; ".join(bests) + ". The last column is the graph model minus that model on "
                  "the same bootstrap draws of videos (`stipgraph compare`); bold where its 95% interval excludes "
                  "zero, the only gaps this table shows."]
    return "\n".join(lines).strip()


def paired_table(pairs: dict[str, dict[str, Any]]) -> str:
    """docs/results.md: first - second on every headline figure of its protocol, paired."""
    lines = ["| protocol | first | minus | figure | difference [paired 95%] | ahead |", "|---|---|---|---|---|---|"]
    for name, comparison in pairs.items():
        protocol = protocol_of(name)
        first, second = (comparison[side].removeprefix(protocol + "_") for side in ("first", "second"))
        for key in HEADLINE[protocol]:
            ahead = compare.ahead(compare.lookup(comparison["difference"], key), first, second)
            lines.append(f"| {TITLES[protocol]} | {first} | {second} | {NAMES.get(key, key)} | "
                         f"{difference_cell(comparison, key)} | {ahead} |")
    return "\n".join(lines)


def protocol_table(results: dict[str, dict[str, Any]], protocol: str, commands: dict[str, str]) -> str:
    head = "| model | windows | " + " | ".join(COLUMNS) + " | onset auc | crossing accuracy | temperature | cv options |"
    lines = [head, "|" + "---|" * (len(COLUMNS) + 6)]
    for name, result in results.items():
        if not name.startswith(protocol + "_"):
            continue
        model = name.removeprefix(protocol + "_")
        cells = [cell(result, key) for key in COLUMNS]
        lines.append(f"| {model} | {result['windows']} | " + " | ".join(cells)
                     + f" | {cell(result, 'onset.auc')} | {cell(result, 'crossing.accuracy_mean')}"
                     + f" | {result['temperature']:.3f} | `{commands[name]}` |")
    return "\n".join(lines)


def figures(results: dict[str, dict[str, Any]], out: Path, folder: Path) -> list[str]:
    """The figures of docs/results.md: accuracy per future frame (30/60/90), reliability, training loss."""
    from stipgraph.graphmodel.evaluation import report

    out.mkdir(parents=True, exist_ok=True)
    written = []
    horizons = [(name, results[name]) for name in ("paper_h30_graph", "paper_h60_graph", "paper_h90_graph",
                                                    "paper_h30_boosted_switching") if name in results]
    if horizons:
        labels = [f"{r['model']}, K={r['train']['horizon_frames']}" for _, r in horizons]
        written.append(report.cv_horizon_curves([r for _, r in horizons], labels, out / "horizon_curves.png").name)
    for name in ("paper_h30_graph", "benchmark_beh_graph"):
        if name in results:
            written.append(report.reliability_diagram(results[name], out / f"{name}.reliability.png",
                                                      title=f"{name}: out-of-fold reliability").name)
    csvs = sorted((folder / "cv" / "paper_h30_graph.folds").glob("r0_f*/run/metrics.csv"))
    if csvs:
        written.append(report.fold_loss_curves(csvs, [p.parts[-3] for p in csvs], out / "training_curves.png",
                                               title="graph model, paper protocol K=30: training loss per fold").name)
    return written


def document(results: dict[str, dict[str, Any]], commands: dict[str, str], written: list[str], seconds: float,
             reduced: bool, pairs: dict[str, dict[str, Any]], oriented: dict[str, dict[str, Any]] | None = None) -> str:
    """docs/results.md (`oriented`: the orientation rows' paired differences, `orientation_pairs`)."""
    parts = [
        "# Results on JAAD, geometry mode, by cross-validation",
        "",
        "Every figure here is out of fold: grouped 5-fold cross-validation by video over all 206 labelled "
        "videos of the bundled JAAD annotations (the default train and val splits pooled; the test split is "
        "not part of this project's data and is never read). Folds are stratified by window label; each "
        "fold's model trains on the other four folds with the settings shown and a fixed number of epochs, "
        "nothing selected on the held-out fold. Each cell is the metric of the pooled out-of-fold "
        "predictions and, in brackets, the 95% interval of a bootstrap over videos (1000 draws). A gain "
        "smaller than the intervals is not a gain. `onset` windows are those not crossing at the last "
        "observed frame, `crossing` the ones crossing then. The temperature is fitted on the out-of-fold "
        "logits (`train --from-cv` gives it to the final model).",
        "",
        "Regenerate everything (resumable) with `make results`, which runs",
        "",
        "```",
        "stipgraph features --dataset jaad --sample --out out/results/jaad_geometry.h5",
        "stipgraph cv --cache out/results/jaad_geometry.h5 --folds 5 --json out/results/cv/NAME.json OPTIONS",
        "```",
        "",
        f"for every row, with the OPTIONS of its last column. The cross-validations' own wall times sum to {seconds / 60:.0f} minutes on "
        f"{cpu_model()}, {_cores()} cores"
        + (" (reduced test run)" if reduced else "") + ".",
        "",
        "The graph rows run the graph model with the settings of its default recipe (`--recipe cv`, "
        "`stipgraph/graphmodel/settings/recipes.py`), spelled out in their options. Those settings were chosen on these "
        "same folds among some thirty variants of the graph model (epochs, the switching head and its loss, box "
        "and ego-compensated motion, the pedestrian skip, neighbourhood dropout 0 to 0.95 and node dropout, "
        "weight decay, network size, denser training windows, the start branch's weight 1, 3, 6 or 12, the wide "
        "path's learning rate, width and weight decay, a class-balanced start branch, the scene context beside the "
        "wide path's summary or shifting the stop or every logit, an average of three seeds, an exponential moving "
        "average of the weights, the now shift on every observed frame), so the graph rows carry some selection "
        "optimism; every "
        "other model runs at its defaults. Under the paper protocol the recipe is the two-state head trained "
        "branch by branch, its start branch weighted 6 times, with motion inputs, strong regularisation and the "
        "wide path (a small MLP on the window's box-motion summary shifting the head's logits, its now shift also "
        "added to every observed frame's crossing logit, read from the window up to that frame, and a second MLP "
        "reading the summary beside the last frame's scene context shifting the start logit); under the "
        "benchmark protocol it is the paper's network with the two motion inputs (the "
        "paper-protocol recipe did much worse on JAAD_beh; fewer epochs and training windows nearer the event "
        "were no better). The intervals resample videos, not training runs: "
        "the graph row at 30 frames with the previous recipe (no start-branch weight) run with `--seed 0`, `1` and "
        "`2` spanned 0.008 of accuracy_mean, 0.009 of AUC and 0.009 of onset AUC. On JAAD_beh the seed moves the "
        "rows far more: with seeds 0, 1 and 2 on one thread, the graph model's AUC (benchmark) spanned 0.621 to "
        "0.628 and concat's 0.583 to 0.635 (the README).",
        "",
    ]
    for protocol in (*PROTOCOLS, "paper_h60"):
        if any(name.startswith(protocol + "_") for name in results):
            parts += [f"## {TITLES[protocol]}", "", protocol_table(results, protocol, commands), ""]
    if pairs:
        parts += ["## Paired differences: the graph model minus each model", "",
                  "Both models' out-of-fold predictions of the same windows scored on the same bootstrap draws of "
                  "videos (`stipgraph compare GRAPH.json MODEL.json`): an interval that excludes zero (bold) "
                  "shows a model ahead; one that holds zero shows neither, however the two rows above differ.",
                  "", paired_table(pairs), ""]
    if oriented:
        parts += ["## Paired differences with body orientation", "",
                  "Each model with annotated body orientation (`--appearance orientation`) minus the same model "
                  "without it, and the graph model minus boosted_switching, both with it; the rows above named "
                  "`_orientation` give their figures, the table below (the README's) the figures with orientation "
                  "hidden at scoring (`--hide-appearance`).", "",
                  paired_table(oriented), "", orientation_table(results, oriented), ""]
    if written:
        parts += ["## Figures", ""] + [f"![{name}](figures/{name})" for name in written] + [""]
    return "\n".join(parts)


def _cores() -> int:
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def summarised(pairs: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """summary.json's form of paired comparisons: per pair and headline figure, the pooled difference and its
    paired bootstrap mean and interval."""
    return {name: {key: {"value": compare.lookup(pair["value"], key), **(compare.lookup(pair["difference"], key) or {})}
                   for key in HEADLINE[protocol_of(name)]} for name, pair in pairs.items()}


def update_readme(path: Path, table: str) -> None:
    text = path.read_text()
    pattern = re.compile(re.escape(README_START) + ".*?" + re.escape(README_END), re.S)
    if not pattern.search(text):
        raise SystemExit(f"{path} has no {README_START} ... {README_END} block for the headline table")
    path.write_text(pattern.sub(f"{README_START}\n{table}\n{README_END}", text))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("out/results"), help="working folder (caches, folds, JSON)")
    parser.add_argument("--docs", type=Path, default=Path("docs"), help="where results.md and figures/ go")
    parser.add_argument("--readme", type=Path, default=Path("README.md"), help="README to update ('none': leave it)")
    parser.add_argument("--cache", type=Path, default=None, help="use this cache instead of extracting one")
    parser.add_argument("--folds", type=int, default=5)
    parser.add_argument("--bootstrap", type=int, default=1000)
    parser.add_argument("--reduced", action="store_true", help="a small run for the tests: two models, tiny settings")
    parser.add_argument("--jobs", type=int, default=1,
                        help="cross-validations run at once, each its own process (2 on a 2-core machine: the small "
                             "models use a core each better than two threads of one)")
    parser.add_argument("--only", default=None,
                        help="comma-separated run-name patterns (e.g. '*_boosted,paper_h30_*'): run just these, "
                             "write no documents")
    args = parser.parse_args(argv)
    started = time.perf_counter()
    args.out.mkdir(parents=True, exist_ok=True)
    cache = args.cache or args.out / "jaad_geometry.h5"
    if args.cache is None and not cache.exists():
        stipgraph("features", "--dataset", "jaad", "--sample", "--out", str(cache), "--no-progress")
    seconds: dict[str, float] = {}
    selected = runs(args.reduced)
    if args.only:
        patterns = args.only.split(",")
        selected = {name: options for name, options in selected.items()
                    if any(fnmatch.fnmatch(name, pattern) for pattern in patterns)}
    def cross_validate(name: str, options: list[str]) -> None:
        begin = time.perf_counter()
        stipgraph("cv", "--cache", str(cache), "--json", str(args.out / "cv" / f"{name}.json"), "--folds",
                  str(args.folds), "--bootstrap", str(args.bootstrap), "--no-progress", *options)
        seconds[name] = round(time.perf_counter() - begin, 1)

    commands = {name: " ".join(options) for name, options in selected.items()}
    todo = [(name, options) for name, options in selected.items() if not finished(args.out / "cv" / f"{name}.json")]
    todo.sort(key=lambda item: LONGEST_FIRST.index(item[0]) if item[0] in LONGEST_FIRST else len(LONGEST_FIRST))
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:  # each job is a `stipgraph cv` process of its own
        for done in [pool.submit(cross_validate, name, options) for name, options in todo]:
            done.result()
    results = {name: json.loads((args.out / "cv" / f"{name}.json").read_text()) for name in selected}
    total = time.perf_counter() - started
    if args.only:
        print(json.dumps({"seconds": seconds, "total_seconds": round(total, 1)}, indent=2))
        return
    total = sum(result.get("seconds", 0.0) for result in results.values())
    written = figures(results, args.docs / "figures", args.out)
    pairs = paired_differences(results, args.out, args.bootstrap)
    oriented = orientation_pairs(results, args.out, args.bootstrap)
    (args.docs / "results.md").write_text(document(results, commands, written, total, args.reduced, pairs,
                                                           oriented))
    table = "\n\n".join(part for part in (headline(results, pairs), orientation_table(results, oriented)) if part)
    if str(args.readme) != "none":
        update_readme(args.readme, table)
    summary = {"seconds": seconds, "total_seconds": round(total, 1), "figures": written,
               "best": {protocol: best_model(results, protocol, keys[1]) for protocol, keys in HEADLINE.items()},
               "graph_minus": summarised(pairs), "orientation": summarised(oriented)}
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
