"""Stage-two commands: train, cv, compare, eval, ensemble and the demo (parse -> config -> run -> print)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import click

from stipgraph.commands.common import check_outputs, format_metrics, guarded
from stipgraph.errors import InputError
from stipgraph.graphmodel.settings.config import (
    DEFAULT_OBS_FRAMES,
    FINAL_RUN,
    LABELLED_SPLITS,
    SPLITS,
    CrossingTrainConfig,
    CVConfig,
    EvalConfig,
    choices_of,
    default_of,
    fields_with,
)
from stipgraph.graphmodel.settings.model import ModelConfig
from stipgraph.graphmodel.settings.recipes import DEFAULT_RECIPE, RECIPES
from stipgraph.graphmodel.settings.registry import help_text
from stipgraph.io import same_file
from stipgraph.protocols import PROTOCOLS, SUBSETS


def _text(value: Any) -> str:
    """A default as the help shows it: 1024.0 as 1024, a tuple as comma-separated values."""
    if isinstance(value, float) and value.is_integer():
        return str(int(value))
    if isinstance(value, tuple):
        return ",".join(map(str, value))
    return str(value)


def _default(cls: type, name: str) -> str:
    """`[default: X]`, X the config class's own default of field `name`."""
    return f"[default: {_text(default_of(cls, name))}]"


def _obs_default() -> str:
    """The observed frames each protocol takes when none is given, e.g. `30 paper and location, 16 benchmark`."""
    by_value: dict[int, list[str]] = {}
    for protocol, frames in DEFAULT_OBS_FRAMES.items():
        by_value.setdefault(frames, []).append(protocol)
    return ", ".join(f"{frames} {' and '.join(names)}" for frames, names in by_value.items())


def _settings_options(command: Callable[..., Any]) -> Callable[..., Any]:
    """The model and training settings `train` and `cv` share; their choices and defaults are the configs' own."""
    crossing, model = CrossingTrainConfig, ModelConfig
    recipe_epochs = RECIPES[DEFAULT_RECIPE]["graph"]["paper"]["epochs"]
    options = [
        click.option("--cache", type=click.Path(path_type=Path), required=True, help="Feature cache (X.h5)."),
        click.option("--model", default=default_of(crossing, "model"), show_default=True, help=help_text() + "."),
        click.option("--protocol", type=click.Choice(choices_of(crossing, "protocol")), default=None,
                     help="Crossing models: the paper's windows or the PedestrianActionBenchmark's "
                          f"{_default(crossing, 'protocol')}."),
        click.option("--subset", type=click.Choice(choices_of(crossing, "subset")), default=None,
                     help=f"Benchmark sample set: behaviour tracks, or with bystanders {_default(crossing, 'subset')}."),
        click.option("--obs", "obs_frames", type=click.IntRange(1), default=None,
                     help=f"Observed frames T [default: {_obs_default()}]."),
        click.option("--horizon", "horizon_frames", type=click.IntRange(1),
                     default=default_of(crossing, "horizon_frames"), show_default=True,
                     help="Future frames K to predict (paper protocol, location)."),
        click.option("--stride", "stride_frames", type=click.IntRange(1), default=default_of(crossing, "stride_frames"),
                     show_default=True, help="Window stride in frames (paper protocol, location)."),
        click.option("--epochs", type=click.IntRange(1), default=None,
                     help=f"Training epochs [default: the recipe's (the graph model, paper protocol: {recipe_epochs}), "
                          f"else {default_of(crossing, 'epochs')}]."),
        click.option("--seed", type=int, default=default_of(crossing, "seed"), show_default=True),
        click.option("--lr", type=float, default=None, help=f"Learning rate {_default(crossing, 'lr')}."),
        click.option("--patience", type=click.IntRange(0), default=None,
                     help="Stop after this many epochs without a better val score (0: never) "
                          f"{_default(crossing, 'patience')}."),
        click.option("--lr-schedule", type=click.Choice(choices_of(crossing, "lr_schedule")), default=None,
                     help="cosine: anneal over --epochs; plateau: halve on a 2-epoch val-loss plateau; "
                          f"none: constant {_default(crossing, 'lr_schedule')}."),
        click.option("--init", type=click.Path(path_type=Path), default=None,
                     help="Initialise from a trained run (the paper's recipe: a concat run, then the graph)."),
        click.option("--graph-layers", type=click.IntRange(0, 8), default=None,
                     help=f"Graph-convolution layers (0: none) {_default(model, 'graph_layers')}."),
        click.option("--adjacency-norm", type=click.Choice(choices_of(model, "adjacency_norm")), default=None,
                     help="row: each row of the adjacency sums to 1; none: raw edge weights "
                          f"{_default(model, 'adjacency_norm')}."),
        click.option("--features", type=click.Choice(choices_of(model, "features")), default=None,
                     help=f"Node features the crossing networks see {_default(model, 'features')}."),
        click.option("--appearance", type=click.Choice(choices_of(crossing, "appearance")), default=None,
                     help="Crossing models: per-box appearance flags the pedestrian node reads beside its box (a "
                          "JAAD cache's; unknown where a box has none): none, orientation (front/back/left/right), "
                          "or all (orientation and the 20 appearance flags); training hides them on a random "
                          f"--set appearance_dropout share of windows (default {default_of(crossing, 'appearance_dropout')}) "
                          f"{_default(crossing, 'appearance')}."),
        click.option("--batch-size", type=click.IntRange(1), default=None,
                     help=f"Windows per batch {_default(crossing, 'batch_size')}."),
        click.option("--resident-mb", type=click.FloatRange(0), default=None,
                     help="Hold a split's track arrays in memory when they fit in this many MB, else stream "
                          f"them from the cache within it (0: always hold) {_default(crossing, 'resident_mb')}."),
        click.option("--recipe", type=click.Choice(tuple(RECIPES)), default=DEFAULT_RECIPE, show_default=True,
                     help="Settings not given otherwise: cv, those chosen by cross-validation for the model and "
                          "protocol (docs/results.md; the graph model's switching head, motion inputs and "
                          "regularisation); paper, the paper's network as published."),
        click.option("--set", "overrides", multiple=True, metavar="NAME=VALUE",
                     help="Any other training setting, or a setting of the model, e.g. "
                          "--set graph_type=fully_connected "
                          "--set pedestrian_gru=false (repeatable; see docs/val_results.md for the switches)."),
        click.option("--trapezoid", default=None, metavar="X1,Y1,...,X4,Y4",
                     help="Location model: the image region the car covers, 4 normalised corners "
                          "[default: the bottom-centre road region]."),
    ]
    for option in reversed(options):
        command = option(command)
    return command


def _train_options(command: Callable[..., Any]) -> Callable[..., Any]:
    """`train`'s options: the shared settings, the run folder, resume, the splits fitted on."""
    options = [
        click.option("--out", type=click.Path(path_type=Path), required=True, help="Run folder to write."),
        click.option("--resume", is_flag=True, default=None,
                     help="Continue RUN/last.pt of an interrupted run (same options); starts afresh if none."),
        click.option("--train-splits", type=click.Choice(("train", ",".join(LABELLED_SPLITS))), default=None,
                     help="Fit on train and select the epoch on val, or fit on train and val with nothing to select "
                          f"on (every epoch runs, the last is kept) {_default(CrossingTrainConfig, 'train_splits')}."),
        click.option("--from-cv", type=click.Path(path_type=Path), default=None, metavar="CV.json",
                     help="Train the final model of a cross-validation on train and val: every setting and the "
                          "temperature come from this `stipgraph cv --json` file (give only --cache, --out, --seed)."),
    ]
    for option in reversed(options):
        command = option(command)
    return _settings_options(command)


def _flags() -> dict[str, str]:
    """The current command's option names -> their flags (horizon_frames -> --horizon), for one-line errors."""
    return {param.name: param.opts[0] for param in click.get_current_context().command.params if param.opts}


def _without_defaults_set(options: dict[str, Any], overrides: tuple[str, ...]) -> dict[str, Any]:
    """`options` less those left at their default that a `--set` item gives, so `--set seed=3` without `--seed`
    takes 3 rather than being refused as given twice."""
    context = click.get_current_context()
    named = {item.partition("=")[0].strip().replace("-", "_") for item in overrides}
    return {name: value for name, value in options.items()
            if name not in named or context.get_parameter_source(name) != click.core.ParameterSource.DEFAULT}


def _cache_files(cache: Path | None) -> list[Path]:
    """A cache and its index: inputs no output may overwrite."""
    from stipgraph.cache.schema import index_path

    return [] if cache is None else [Path(cache), index_path(Path(cache))]


def _refuse_horizon_of_benchmark(options: dict[str, Any]) -> None:
    """`--horizon` given with `--protocol benchmark`, which predicts one label per window: refused, not ignored."""
    context = click.get_current_context()
    if (options.get("protocol") == "benchmark"
            and context.get_parameter_source("horizon_frames") == click.core.ParameterSource.COMMANDLINE):
        raise InputError("--horizon does not apply to --protocol benchmark, which predicts one label per window "
                         "(crossing within its event window); drop --horizon")


@click.command()
@_train_options
@guarded
def train(overrides: tuple[str, ...], from_cv: Path | None, **options: Any) -> None:
    """Stage two: train on the train split of a cache, select the epoch on val.

    `--train-splits train,val` (or `--from-cv CV.json`) fits on every labelled video instead.
    `--model location` trains the location-centric variant: will any pedestrian be crossing
    inside the trapezoid the car covers within the horizon. Under `torchrun --nproc-per-node N
    -m stipgraph train ...` N processes train one model with DDP (gloo on the CPU, NCCL on GPUs);
    `--batch-size` stays the windows per step over all of them; rank 0 writes the run folder.
    """
    check_outputs(folders=[options["out"]], inputs=_cache_files(options["cache"]) + [from_cv],
                  runs=[options.get("init")])
    from stipgraph.graphmodel.settings.options import train_config, train_config_from_cv
    from stipgraph.graphmodel.training import distributed
    from stipgraph.graphmodel.training import train as training

    if options.get("train_splits"):
        options["train_splits"] = tuple(options["train_splits"].split(","))
    if from_cv is not None:
        context = click.get_current_context()
        beside = {*fields_with(CrossingTrainConfig, FINAL_RUN), "from_cv"}
        given = sorted(name for name in context.params if name not in beside
                       and context.get_parameter_source(name) == click.core.ParameterSource.COMMANDLINE)
        config = train_config_from_cv(from_cv, given, _flags(), cache=options["cache"], out=options["out"],
                                      seed=options["seed"], resume=options.get("resume"))
    else:
        _refuse_horizon_of_benchmark(options)
        config = train_config(overrides, _flags(), **_without_defaults_set(options, overrides))
    result = training.run(config)
    if result.get("skipped"):  # a classical model under torchrun, on a rank other than 0
        click.echo(result["skipped"], err=True)
    elif distributed.is_main_process():
        click.echo(f"best epoch {result.get('best_epoch')}; run written to {options['out']}")


@click.command()
@_settings_options
@click.option("--json", "json_out", type=click.Path(path_type=Path), required=True, help="Write the results here.")
@click.option("--out", type=click.Path(path_type=Path), default=None,
              help="Folder of the fold runs [default: beside --json, CV.folds/].")
@click.option("--folds", type=click.IntRange(2), default=default_of(CVConfig, "folds"), show_default=True)
@click.option("--repeats", type=click.IntRange(1), default=default_of(CVConfig, "repeats"), show_default=True,
              help="Cross-validations with other fold seeds, pooled.")
@click.option("--fold-seed", type=int, default=default_of(CVConfig, "fold_seed"), show_default=True,
              help="Seed of the first repeat's folds.")
@click.option("--bootstrap", type=click.IntRange(0), default=default_of(CVConfig, "bootstrap"), show_default=True,
              help="Draws of the video bootstrap behind each interval.")
@click.option("--hide-appearance", is_flag=True,
              help="Also score every fold with the appearance flags hidden (unknown), under `hidden` in the JSON.")
@click.option("--no-progress", is_flag=True, help="Hide the per-fold progress bar.")
@guarded
def cv(overrides: tuple[str, ...], json_out: Path, out: Path | None, folds: int, repeats: int, fold_seed: int,
       bootstrap: int, hide_appearance: bool, no_progress: bool, **options: Any) -> None:
    """Grouped k-fold cross-validation over every labelled video (train and val; never test).

    Folds are disjoint by video and stratified by label; each fold's model trains on the other
    folds with the given settings, a fixed number of epochs and nothing selected on the held-out
    fold. Prints and writes the pooled out-of-fold metrics with video-bootstrap 95% intervals,
    the onset and already-crossing windows apart. Run again to resume after an interruption.
    """
    check_outputs(files=[json_out], folders=[out or Path(json_out).with_suffix(".folds")],
                  inputs=_cache_files(options["cache"]), runs=[options.get("init")])
    from stipgraph.graphmodel.experiments.cv import run_cv
    from stipgraph.graphmodel.settings.options import train_config

    _refuse_horizon_of_benchmark(options)
    settings = train_config(overrides, _flags(), out=out or Path(json_out).with_suffix(".folds"),
                            **_without_defaults_set(options, overrides))
    config = CVConfig(train=settings, json_out=json_out, out=out, folds=folds, repeats=repeats,
                      fold_seed=fold_seed, bootstrap=bootstrap, hide_appearance=hide_appearance,
                      progress=not no_progress)
    result = run_cv(config)
    summary = {**result["value"], "ci95": result["metrics"], "split": f"cv ({result['videos']} videos)",
               "protocol": result["train"].get("protocol", result["task"]), "horizon": result["train"]["horizon_frames"],
               "temperature": result["calibration"]["temperature"], "fitted_on": "cv"}
    click.echo(format_metrics(summary))
    if "hidden" in result:
        click.echo("with the appearance flags hidden:")
        click.echo(format_metrics({**result["hidden"]["value"], "ci95": result["hidden"]["metrics"],
                                   "split": summary["split"], "protocol": summary["protocol"],
                                   "horizon": summary["horizon"]}))
    click.echo(f"cross-validation written to {json_out}")


@click.command()
@click.argument("first", type=click.Path(path_type=Path))
@click.argument("second", type=click.Path(path_type=Path))
@click.option("--bootstrap", type=click.IntRange(1), default=1000, show_default=True,
              help="Draws of the paired video bootstrap.")
@click.option("--json", "json_out", type=click.Path(path_type=Path), default=None, help="Write the comparison here.")
@guarded
def compare(first: Path, second: Path, bootstrap: int, json_out: Path | None) -> None:
    """Paired difference FIRST - SECOND of two cross-validations (`stipgraph cv` JSONs) of the same windows.

    Both are scored on the same bootstrap draws of videos, so each difference gets an interval of
    its own, narrower than the two models' intervals side by side; where it holds zero, neither
    model is shown ahead.
    """
    check_outputs(files=[json_out], inputs=[first, second])
    from stipgraph.graphmodel.experiments import compare as comparison
    from stipgraph.io import write_json_atomic

    one, two = comparison.load_pooled(first), comparison.load_pooled(second)
    result = comparison.paired(one, two, draws=bootstrap)
    click.echo(comparison.table(result, one.value, two.value))
    if json_out:
        write_json_atomic(json_out, result)
        click.echo(f"comparison written to {json_out}")


@click.command("eval")
@click.option("--cache", type=click.Path(path_type=Path), required=True, help="Feature cache (X.h5).")
@click.option("--checkpoint", type=click.Path(path_type=Path), required=True, help="Run folder written by train.")
@click.option("--split", type=click.Choice(SPLITS), default=default_of(EvalConfig, "split"), show_default=True)
@click.option("--horizon", "horizon_frames", type=click.IntRange(1), default=None,
              help="Future frames to score [default: the model's].")
@click.option("--protocol", type=click.Choice(PROTOCOLS), default=None, help="[default: the run's]")
@click.option("--subset", type=click.Choice(SUBSETS), default=None, help="[default: the run's]")
@click.option("--json", "json_out", type=click.Path(path_type=Path), default=None, help="Write the metrics here.")
@click.option("--reliability", "reliability_out", type=click.Path(path_type=Path), default=None,
              help="Write a reliability diagram (before/after temperature scaling fitted on val) as PNG.")
@click.option("--resident-mb", type=click.FloatRange(0), default=None,
              help="Memory budget for track arrays; larger splits stream from the cache "
                   f"{_default(EvalConfig, 'resident_mb')}.")
@click.option("--bootstrap", type=click.IntRange(0), default=None,
              help="Draws of the video bootstrap behind each 95% interval (0: no intervals) "
                   f"{_default(EvalConfig, 'bootstrap')}.")
@click.option("--hide-appearance", is_flag=True,
              help="Score a run trained with --appearance with every box's appearance flags hidden (unknown).")
@guarded
def evaluate(**options: Any) -> None:
    """Score a trained run on one split and print the metrics."""
    check_outputs(files=[options.get("json_out"), options.get("reliability_out")],
                  inputs=_cache_files(options["cache"]), runs=[options["checkpoint"]])
    if options.get("json_out") and options.get("reliability_out") and same_file(options["json_out"],
                                                                                  options["reliability_out"]):
        raise InputError("--json and --reliability name one file; give each its own", options["json_out"])
    from stipgraph.graphmodel.evaluation import evaluate as evaluation
    from stipgraph.graphmodel.settings.config import EvalConfig

    result = evaluation.run(EvalConfig(**{key: value for key, value in options.items() if value is not None}))
    click.echo(format_metrics(result))
    if options.get("json_out"):
        click.echo(f"metrics written to {options['json_out']}")


@click.command()
@click.option("--cache", type=click.Path(path_type=Path), required=True, help="Feature cache (X.h5).")
@click.option("--checkpoint", "checkpoints", type=click.Path(path_type=Path), multiple=True, required=True,
              help="A run folder written by train; give two or more.")
@click.option("--split", type=click.Choice(SPLITS), default=default_of(EvalConfig, "split"), show_default=True)
@click.option("--horizon", "horizon", type=click.IntRange(1), default=None,
              help="Future frames to score [default: the shortest member's].")
@click.option("--json", "json_out", type=click.Path(path_type=Path), default=None, help="Write the metrics here.")
@guarded
def ensemble(cache: Path, checkpoints: tuple[Path, ...], split: str, horizon: int | None,
             json_out: Path | None) -> None:
    """Score the mean crossing probability of several runs (graph, baselines, boosted) on one split.

    The members must be trained with the same protocol, subset, observed frames and stride on
    this cache; each weighs the same, so nothing is tuned on the split scored.
    """
    check_outputs(files=[json_out], inputs=_cache_files(cache), runs=checkpoints)
    from stipgraph.graphmodel.evaluation.ensemble import run_ensemble

    result = run_ensemble(cache, list(checkpoints), split=split, horizon=horizon, json_out=json_out)
    click.echo(f"members: {', '.join(result['members'])}")
    click.echo(format_metrics(result))
    if json_out:
        click.echo(f"metrics written to {json_out}")



@click.command()
@click.option("--out", type=click.Path(path_type=Path), default=Path("out/demo"), show_default=True,
              help="Working folder for the demo's dataset, cache and run.")
@click.option("--epochs", type=click.IntRange(1), default=None, help="Training epochs [default: the trainer's].")
@guarded
def demo(out: Path, epochs: int | None) -> None:
    """Run the whole pipeline on the bundled JAAD annotations (default train and val videos)."""
    check_outputs(folders=[out])
    from stipgraph.demo import next_steps, run_demo

    result = run_demo(out, epochs=epochs, say=click.echo)
    for title, metrics in result.results:
        click.echo(title)
        click.echo(format_metrics(metrics))
    click.echo("\n".join(next_steps(result)))
