"""Commands that run a trained model outside training: predict (a forecast video) and export (the online step)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click

from stipgraph.commands.common import check_outputs, guarded
from stipgraph.datasets.registry import DATASETS
from stipgraph.errors import InputError


@click.command()
@click.option("--checkpoint", type=click.Path(path_type=Path), required=True, help="Run folder written by train.")
@click.option("--out", type=click.Path(path_type=Path), required=True, help="The video to write (OUT.mp4).")
@click.option("--dataset", type=click.Choice(DATASETS), default=None,
              help="Dataset format of ROOT (with --root and --video).")
@click.option("--root", type=click.Path(path_type=Path), default=None, help="Dataset root folder.")
@click.option("--video", "video_id", default=None, help="Video id in ROOT, e.g. video_0001.")
@click.option("--annotations", type=click.Path(path_type=Path), default=None,
              help="Instead of a dataset: one annotation file of your own clip, in the JAAD format.")
@click.option("--clip", type=click.Path(path_type=Path), default=None,
              help="The clip --annotations describes (without: a blank canvas, geometry mode only).")
@click.option("--calibrated", is_flag=True, help="Apply the run's temperature (its calibration.json).")
@click.option("--stride", type=click.IntRange(1), default=1, show_default=True,
              help="Recurrent models: start a window every STRIDE frames (T/STRIDE chains per pedestrian).")
@click.option("--patience", type=click.IntRange(0), default=30, show_default=True,
              help="Frames a track may go unseen before it is dropped.")
@click.option("--cache", type=click.Path(path_type=Path), default=None,
              help="[visual] The run's training cache, for its crop settings [default: the path the run recorded].")
@click.option("--encoder", type=click.Path(path_type=Path), default=None,
              help="[visual] The stipgraph pretrain checkpoint of the run's encoders, if they came from one.")
@click.option("--weights", type=click.Path(path_type=Path), default=None,
              help="[visual] ImageNet ResNet-18 weights [default: the torch hub cache].")
@click.option("--no-progress", is_flag=True, help="Hide the per-frame progress bar.")
@guarded
def predict(checkpoint: Path, out: Path, dataset: str | None, root: Path | None, video_id: str | None,
            annotations: Path | None, clip: Path | None, no_progress: bool, **options: Any) -> None:
    """Render a video with every annotated pedestrian's forecast: box colour = crossing probability at the
    end of the horizon (green 0, red 1), bar = the K-frame forecast; same frame count and size as the
    source, or a blank canvas where the dataset has no video."""
    check_outputs(files=[out], inputs=[annotations, clip], runs=[checkpoint])
    from stipgraph import render

    if annotations is not None:
        if dataset or root or video_id:
            raise InputError("give either --annotations (and --clip) or --dataset, --root and --video, not both")
        source = render.clip_source(annotations, clip)
    else:
        if not (dataset and root and video_id):
            raise InputError("give --dataset, --root and --video (or --annotations FILE for your own clip)")
        if clip is not None:
            raise InputError("--clip goes with --annotations; a dataset's video comes from its root")
        source = render.dataset_source(dataset, root, video_id)
        check_outputs(files=[out], inputs=[source.clip])  # the dataset's own video
    settings = {key: value for key, value in options.items() if value is not None}
    result = render.render(source, checkpoint, out, progress=not no_progress, options=settings)
    canvas = "blank canvas" if result["blank"] else "video frames"
    click.echo(f"{result['frames']} frames {result['width']}x{result['height']} ({canvas}) written to {out}")


@click.command("export")
@click.option("--checkpoint", type=click.Path(path_type=Path), required=True, help="Run folder written by train.")
@click.option("--format", "format_", type=click.Choice(["torchscript", "onnx"]), required=True)
@click.option("--out", type=click.Path(path_type=Path), required=True,
              help="File to write; FILE-stem.example.npz beside it holds example inputs and PyTorch's outputs.")
@click.option("--stride", type=click.IntRange(1), default=1, show_default=True,
              help="Start a window every STRIDE frames (T/STRIDE chains per pedestrian).")
@guarded
def export_command(checkpoint: Path, format_: str, out: Path, stride: int) -> None:
    """Export the online step of a graph or concat run: one frame of P pedestrians and their recurrent
    states in, K future crossing logits and the next states out."""
    check_outputs(files=[out], runs=[checkpoint])
    from stipgraph.export import export

    result = export(checkpoint, format_, out, stride=stride)
    click.echo(f"online step ({result['chains']} chains per pedestrian, horizon {result['horizon']}) written to "
               f"{result['file']}; inputs {', '.join(result['inputs'])}; outputs {', '.join(result['outputs'])}; "
               f"example {result['example']}")
    if result["appearance_columns"]:
        click.echo(f"its pedestrian input ends with the appearance columns {', '.join(result['appearance_columns'])} "
                   "(flags, unknown as 0, then known)")
