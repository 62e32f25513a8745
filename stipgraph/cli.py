"""Command line: parses options, calls the run functions of each stage, prints results."""

from __future__ import annotations

import functools
import sys
import traceback
from pathlib import Path
from typing import Any, Callable

import click

from stipgraph import __version__
from stipgraph.errors import InputError

METRIC_ORDER = (
    "accuracy_mean", "accuracy_last", "auc", "auc_benchmark", "f1", "precision", "recall", "ece", "ece_calibrated",
)


def _fail(message: str, debug: bool) -> None:
    if debug:
        traceback.print_exc()
    click.echo(f"error: {message}", err=True)
    sys.exit(2)


def guarded(command: Callable[..., Any]) -> Callable[..., Any]:
    """Turn bad input into one line on stderr and exit code 2 (a traceback only with --debug)."""

    @functools.wraps(command)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        debug = bool(click.get_current_context().find_root().params.get("debug"))
        try:
            return command(*args, **kwargs)
        except InputError as error:
            _fail(str(error), debug)
        except OSError as error:
            where = f"{error.filename}: " if getattr(error, "filename", None) else ""
            _fail(f"{where}{error.strerror or error}", debug)
        except KeyboardInterrupt:
            _fail("interrupted; rerun the same command (train: with --resume) to continue", debug)

    return wrapper


def format_metrics(result: dict[str, Any]) -> str:
    """Human-readable lines for an eval result (the JSON file keeps every key)."""

    def line(values: dict[str, Any]) -> str:
        parts = []
        for key in METRIC_ORDER:
            if key not in values:
                continue
            value = values.get(key)
            parts.append(f"{key} {value:.4f}" if isinstance(value, (int, float)) else f"{key} n/a")
        return "  ".join(parts)

    head = (
        f"split {result.get('split')}  protocol {result.get('protocol')}"
        f"  horizon {result.get('horizon')}  samples {result.get('samples')}"
    )
    if isinstance(result.get("temperature"), (int, float)):
        head += f"  temperature {result['temperature']:.3f} (fitted on val)"
    lines = [head, line(result)]
    onset = result.get("onset")
    if isinstance(onset, dict) and onset.get("samples"):
        lines.append(f"onset ({onset['samples']} windows not crossing at the last observed frame)")
        lines.append(line(onset))
    return "\n".join(lines)


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, prog_name="stipgraph")
@click.option("--debug", is_flag=True, help="Show full tracebacks instead of one-line errors.")
def main(debug: bool) -> None:
    """Predict whether pedestrians are about to cross, with spatiotemporal graphs.

    Stage one (`features`) reads a dataset once and writes a feature cache; stage two
    (`train`, `eval`) works on that cache alone. `demo` runs both on the bundled copy of
    the real JAAD annotations.
    """


@main.command()
@click.option("--dataset", type=click.Choice(["jaad", "stip", "pie"]), required=True, help="Dataset format of ROOT.")
@click.option("--root", type=click.Path(path_type=Path), default=None,
              help="Dataset root folder (or --sample when you have none).")
@click.option("--sample", is_flag=True,
              help="No dataset at hand: extract the JAAD annotations bundled with stipgraph (jaad) or a small "
                   "synthetic dataset in the real format, generated beside --out (stip, pie).")
@click.option("--out", type=click.Path(path_type=Path), required=True, help="Cache to write (X.h5, plus X.parquet).")
@click.option(
    "--mode",
    type=click.Choice(["geometry", "visual"]),
    default="geometry",
    show_default=True,
    help="geometry: from annotations alone; visual: from video frames.",
)
@click.option("--split-type", default="default", show_default=True, help="Which split_ids folder assigns splits.")
@click.option("--max-objects", type=click.IntRange(1, 64), default=10, show_default=True, help="Object nodes per frame.")
@click.option("--shard", default=None, metavar="I/N",
              help="Extract only the I-th of N deterministic shares of the videos (join with merge-cache).")
@click.option("--no-progress", is_flag=True, help="Hide the per-video progress bar.")
@click.option("--encoder", default=None, metavar="imagenet|random|FILE",
              help="[visual] Frozen ResNet-18 weights: imagenet (torchvision IMAGENET1K_V1: from --weights or the "
                   "torch hub cache, downloaded there by torchvision when missing unless --offline), random (fixed "
                   "seeds; tests only), or a checkpoint written by stipgraph pretrain.  [default: imagenet]")
@click.option("--offline", is_flag=True, default=None,
              help="Never download weights (as STIPGRAPH_OFFLINE=1): missing weights are one error naming the file.")
@click.option("--weights", type=click.Path(path_type=Path), default=None, metavar="FILE",
              help="[visual] The ImageNet weights file resnet18-f37072fd.pth [default: "
                   "$TORCH_HOME/hub/checkpoints/resnet18-f37072fd.pth].")
@click.option("--segmenter", type=click.Choice(["gt", "maskrcnn", "stip"]), default=None,
              help="[visual] Objects of interest: gt (annotated boxes as masks), maskrcnn (COCO Mask R-CNN, "
                   "see --segmenter-weights) or stip (STIP's instance mask files).  [default: gt]")
@click.option("--segmenter-weights", type=click.Path(path_type=Path), default=None, metavar="FILE",
              help="[visual] Mask R-CNN weights maskrcnn_resnet50_fpn_coco-bf2d0c1e.pth [default: the torch hub "
                   "cache, downloaded there when missing unless --offline].")
@click.option("--input-size", type=click.IntRange(32, 1024), default=None,
              help="[visual] Side of the square encoder input in pixels.  [default: 224]")
@click.option("--batch-size", type=click.IntRange(1), default=None,
              help="[visual] Images per encoder forward pass (memory vs speed; part of the configuration, "
                   "since it can change the last bits of the features).  [default: 32]")
@click.option("--pedestrian-margin", type=click.FloatRange(0), default=None,
              help="[visual] Margin around each pedestrian crop, as a fraction of the box size.  [default: 0.1]")
@click.option("--box-descriptors", is_flag=True, default=None,
              help="[visual] Append geometry mode's box and motion descriptors to the pedestrian feature.")
@click.option("--three-camera/--front-only", "three_camera", default=None,
              help="[visual, stip] Three cameras: side-camera pedestrians are cropped from their own video and "
                   "join the front graph shifted one image width left or right; front only: side-camera "
                   "tracks are left out and no side video is read.  [default: --three-camera]")
@guarded
def features(
    dataset: str,
    root: Path | None,
    sample: bool,
    out: Path,
    mode: str,
    split_type: str,
    max_objects: int,
    shard: str | None,
    no_progress: bool,
    **visual_options: Any,
) -> None:
    """Stage one: read a dataset and write the per-frame feature cache.

    Every video is processed (splits live in the index). Each finished video is kept on
    disk, so an interrupted run resumes: rerun the same command.

    Visual mode decodes the videos (JAAD: ROOT/JAAD_clips/<video>.mp4; PIE:
    ROOT/PIE_clips/<set>/<video>.mp4; STIP: ROOT/<seq>/<seq>_<camera>.mkv), crops each
    annotated pedestrian and each union-box object mask and encodes them with frozen
    ResNet-18s; options marked [visual] apply to it alone. Options that change the features
    are part of the cache's configuration, so resuming with other ones is refused.
    """
    from stipgraph.extract.config import FeaturesConfig, parse_shard
    from stipgraph.extract.run import run_features

    if (root is None) == (not sample):
        raise InputError("give either --root DIR (a dataset root) or --sample (bundled or synthetic data), not both"
                         if sample else "missing --root DIR (a dataset root); or pass --sample to use bundled "
                         "(jaad) or synthetic (stip, pie) data")
    if sample:
        from stipgraph.sample_data import sample_root

        root, notice = sample_root(dataset, Path(out).parent)
        click.echo(notice)
    config = FeaturesConfig(
        dataset=dataset,
        root=root,
        out=out,
        mode=mode,
        split_type=split_type,
        max_objects=max_objects,
        progress=not no_progress,
        shard=None if shard is None else parse_shard(shard),
        **{name: value for name, value in visual_options.items() if value is not None},
    )
    path = run_features(config)
    click.echo(f"wrote {path} and {path.with_suffix('.parquet')}")


def _train_options(command: Callable[..., Any]) -> Callable[..., Any]:
    from stipgraph.graphmodel.registry import help_text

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


@main.command()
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


@main.command("eval")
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


@main.command()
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


@main.command()
@click.option("--dataset", type=click.Choice(["jaad", "stip", "pie"]), required=True)
@click.option("--root", type=click.Path(path_type=Path), required=True, help="Dataset root with videos.")
@click.option("--out", type=click.Path(path_type=Path), required=True, help="Run folder (writes encoders.pt).")
@click.option("--epochs", type=click.IntRange(1), default=1, show_default=True)
@click.option("--obs", "obs_frames", type=click.IntRange(1), default=8, show_default=True, help="Observed boxes T.")
@click.option("--horizon", "horizon_frames", type=click.IntRange(1), default=8, show_default=True,
              help="Future boxes K.")
@click.option("--stride", "stride_frames", type=click.IntRange(1), default=8, show_default=True)
@click.option("--frame-step", type=click.IntRange(1), default=1, show_default=True, help="Keep every n-th box.")
@click.option("--batch-size", type=click.IntRange(1), default=4, show_default=True)
@click.option("--lr", type=float, default=1e-4, show_default=True)
@click.option("--input-size", type=click.IntRange(32), default=112, show_default=True)
@click.option("--init", type=click.Choice(["imagenet", "random"]), default="imagenet", show_default=True,
              help="Encoder initialisation (ImageNet weights from the torch cache or --weights).")
@click.option("--weights", type=click.Path(path_type=Path), default=None,
              help="ImageNet ResNet-18 weights file [default: the torch hub cache, downloaded there when missing].")
@click.option("--offline", is_flag=True, help="Never download weights (as STIPGRAPH_OFFLINE=1).")
@click.option("--segmenter", type=click.Choice(["gt", "maskrcnn", "stip"]), default="gt", show_default=True)
@click.option("--segmenter-weights", type=click.Path(path_type=Path), default=None)
@click.option("--max-windows", type=click.IntRange(1), default=None, help="Windows per split and epoch.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--threads", "num_threads", type=click.IntRange(1), default=None, help="Torch CPU threads.")
@click.option("--no-progress", is_flag=True)
@guarded
def pretrain(no_progress: bool, **options: Any) -> None:
    """Train the paper's concat model end to end on frames and save its two encoders.

    Then extract features with them: `features --mode visual --encoder RUN/encoders.pt`.
    """
    from stipgraph.extract.pretrain import PretrainConfig, run_pretrain

    path = run_pretrain(PretrainConfig(progress=not no_progress, **options))
    click.echo(f"wrote {path}")


@main.command("check-cache")
@click.argument("cache", type=click.Path(path_type=Path))
@guarded
def check_cache_command(cache: Path) -> None:
    """Verify every checksum of a cache and its Parquet index against the HDF5 arrays."""
    from stipgraph.cache.check import check_cache

    report = check_cache(cache)
    for line in report.lines():
        click.echo(line, err=not report.ok)
    if not report.ok:
        sys.exit(2)


@main.command("merge-cache")
@click.option("--out", type=click.Path(path_type=Path), required=True, help="Merged cache to write.")
@click.argument("shards", nargs=-1, required=True, type=click.Path(path_type=Path))
@guarded
def merge_cache_command(out: Path, shards: tuple[Path, ...]) -> None:
    """Join the caches of `features --shard i/n` runs into one cache."""
    from stipgraph.cache.merge import merge_caches

    path = merge_caches(list(shards), out)
    click.echo(f"merged {len(shards)} shards into {path}")


@main.command()
@click.option("--format", "dataset_format", type=click.Choice(["jaad", "stip", "pie"]), required=True,
              help="On-disk format to write.")
@click.option("--out", type=click.Path(path_type=Path), required=True, help="Dataset root to create.")
@click.option("--videos", type=click.IntRange(1), default=4, show_default=True)
@click.option("--frames", type=click.IntRange(10), default=None, help="Frames per video [default: per format].")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--no-video", is_flag=True, help="Write annotations only, no video files.")
@click.option("--overwrite", is_flag=True, help="Replace an earlier synthetic dataset at --out.")
@guarded
def synth(dataset_format: str, out: Path, videos: int, frames: int | None, seed: int, no_video: bool,
          overwrite: bool) -> None:
    """Write a synthetic road-scene dataset (real videos, real annotation formats).

    Pedestrians cross only by a rule of the scene (see stipgraph.datasets.synth.scene), so
    a model can learn it. The same seed gives the same dataset.
    """
    from stipgraph.datasets.synth import generate

    root = generate(dataset_format, out, videos=videos, seed=seed, frames=frames,
                    write_videos=not no_video, overwrite=overwrite)
    click.echo(f"wrote a synthetic {dataset_format} dataset to {root}")


@main.command()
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


if __name__ == "__main__":
    main()
