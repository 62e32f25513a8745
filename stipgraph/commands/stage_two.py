"""Stage-two commands: train, eval, ensemble and the demo (parse -> config -> run -> print)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import click

from stipgraph.commands.common import format_metrics, guarded
from stipgraph.graphmodel.registry import help_text


def _train_options(command: Callable[..., Any]) -> Callable[..., Any]:
    options = [
        click.option("--cache", type=click.Path(path_type=Path), required=True, help="Feature cache (X.h5)."),
        click.option("--out", type=click.Path(path_type=Path), required=True, help="Run folder to write."),
        click.option("--model", default="graph", show_default=True, help=help_text() + "."),
        click.option("--protocol", type=click.Choice(["paper", "benchmark"]), default=None,
                     help="Crossing models: the paper's windows or the PedestrianActionBenchmark's [default: paper]."),
        click.option("--subset", type=click.Choice(["beh", "all"]), default=None,
                     help="Benchmark sample set: behaviour tracks, or with bystanders [default: beh]."),
        click.option("--obs", "obs_frames", type=click.IntRange(1), default=None,
                     help="Observed frames T [default: 30 paper and location, 16 benchmark]."),
        click.option("--horizon", "horizon_frames", type=click.IntRange(1), default=30, show_default=True,
                     help="Future frames K to predict (paper protocol, location)."),
        click.option("--stride", "stride_frames", type=click.IntRange(1), default=10, show_default=True,
                     help="Window stride in frames (paper protocol, location)."),
        click.option("--epochs", type=click.IntRange(1), default=None, help="Training epochs [default: 15]."),
        click.option("--seed", type=int, default=0, show_default=True),
        click.option("--lr", type=float, default=None, help="Learning rate [default: 1e-3]."),
        click.option("--patience", type=click.IntRange(0), default=None,
                     help="Stop after this many epochs without a better val score (0: never) [default: 5]."),
        click.option("--lr-schedule", type=click.Choice(["cosine", "plateau", "none"]), default=None,
                     help="cosine: anneal over --epochs; plateau: halve on a 2-epoch val-loss plateau; "
                          "none: constant [default: cosine]."),
        click.option("--init", type=click.Path(path_type=Path), default=None,
                     help="Initialise from a trained run (the paper's recipe: a concat run, then the graph)."),
        click.option("--resume", is_flag=True, default=None,
                     help="Continue RUN/last.pt of an interrupted run (same options); starts afresh if none."),
        click.option("--graph-layers", type=click.IntRange(0, 8), default=None,
                     help="Graph-convolution layers (0: none) [default: 2]."),
        click.option("--adjacency-norm", type=click.Choice(["row", "none"]), default=None,
                     help="row: each row of the adjacency sums to 1; none: raw edge weights [default: row]."),
        click.option("--features", type=click.Choice(["pedestrian_only", "with_context", "with_object_class"]),
                     default=None, help="Node features the crossing networks see [default: with_context]."),
        click.option("--batch-size", type=click.IntRange(1), default=None, help="Windows per batch [default: 64]."),
        click.option("--resident-mb", type=click.FloatRange(0), default=None,
                     help="Hold a split's track arrays in memory when they fit in this many MB, else stream "
                          "them from the cache within it (0: always hold) [default: 1024]."),
        click.option("--set", "overrides", multiple=True, metavar="NAME=VALUE",
                     help="Any other training setting, or a setting of the model, e.g. "
                          "--set graph_type=fully_connected "
                          "--set pedestrian_gru=false (repeatable; see docs/results.md for the switches)."),
        click.option("--trapezoid", default=None, metavar="X1,Y1,...,X4,Y4",
                     help="Location model: the image region the car covers, 4 normalised corners "
                          "[default: the bottom-centre road region]."),
    ]
    for option in reversed(options):
        command = option(command)
    return command


TRAIN_FLAGS = {"protocol": "--protocol", "subset": "--subset", "obs_frames": "--obs", "horizon_frames": "--horizon",
               "stride_frames": "--stride", "graph_layers": "--graph-layers", "adjacency_norm": "--adjacency-norm",
               "features": "--features", "trapezoid": "--trapezoid", "batch_size": "--batch-size",
               "resident_mb": "--resident-mb", "patience": "--patience", "lr_schedule": "--lr-schedule",
               "init": "--init", "lr": "--lr", "epochs": "--epochs"}
"""Option names -> their flags, for one-line errors about an option a model does not have."""


@click.command()
@_train_options
@guarded
def train(overrides: tuple[str, ...], **options: Any) -> None:
    """Stage two: train on the train split of a cache, select the epoch on val.

    `--model location` trains the location-centric variant: will any pedestrian be crossing
    inside the trapezoid the car covers within the horizon.
    """
    from stipgraph.graphmodel import train as training
    from stipgraph.graphmodel.options import train_config

    result = training.run(train_config(overrides, TRAIN_FLAGS, **options))
    click.echo(f"best epoch {result.get('best_epoch')}; run written to {options['out']}")


@click.command("eval")
@click.option("--cache", type=click.Path(path_type=Path), required=True, help="Feature cache (X.h5).")
@click.option("--checkpoint", type=click.Path(path_type=Path), required=True, help="Run folder written by train.")
@click.option("--split", type=click.Choice(["train", "val", "test"]), default="val", show_default=True)
@click.option("--horizon", "horizon_frames", type=click.IntRange(1), default=None,
              help="Future frames to score [default: the model's].")
@click.option("--protocol", type=click.Choice(["paper", "benchmark"]), default=None, help="[default: the run's]")
@click.option("--subset", type=click.Choice(["beh", "all"]), default=None, help="[default: the run's]")
@click.option("--json", "json_out", type=click.Path(path_type=Path), default=None, help="Write the metrics here.")
@click.option("--reliability", "reliability_out", type=click.Path(path_type=Path), default=None,
              help="Write a reliability diagram (before/after temperature scaling fitted on val) as PNG.")
@click.option("--resident-mb", type=click.FloatRange(0), default=None,
              help="Memory budget for track arrays; larger splits stream from the cache [default: 1024].")
@guarded
def evaluate(**options: Any) -> None:
    """Score a trained run on one split and print the metrics."""
    from stipgraph.graphmodel import evaluate as evaluation
    from stipgraph.graphmodel.config import EvalConfig

    result = evaluation.run(EvalConfig(**{key: value for key, value in options.items() if value is not None}))
    click.echo(format_metrics(result))
    if options.get("json_out"):
        click.echo(f"metrics written to {options['json_out']}")


@click.command()
@click.option("--cache", type=click.Path(path_type=Path), required=True, help="Feature cache (X.h5).")
@click.option("--checkpoint", "checkpoints", type=click.Path(path_type=Path), multiple=True, required=True,
              help="A run folder written by train; give two or more.")
@click.option("--split", type=click.Choice(["train", "val", "test"]), default="val", show_default=True)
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
    from stipgraph.graphmodel.ensemble import run_ensemble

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
    from stipgraph.demo import run_demo

    for title, result in run_demo(out, epochs=epochs):
        click.echo(title)
        click.echo(format_metrics(result))
