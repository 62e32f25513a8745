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
              help="Your own video, with --tracks (or --annotations; without a clip: a blank canvas, geometry "
                   "mode only).")
@click.option("--tracks", type=click.Path(path_type=Path), default=None,
              help="With --clip: a multi-object tracker's output for it, MOTChallenge text "
                   "(frame,id,x,y,w,h,conf,...; ByteTrack, OC-SORT and most trackers write it).")
@click.option("--track-classes", type=click.Choice(["mot", "coco"]), default=None,
              help="--tracks has a class column (the 8th): MOTChallenge ids (1 pedestrian, 3-6 vehicles) or COCO "
                   "ids (0 person, 2 car, 9 traffic light, ...) [default: every box is a pedestrian].")
@click.option("--csv", "csv_out", type=click.Path(path_type=Path), default=None,
              help="Also write every forecast, one row per frame and track (frame, track, box, complete, "
                   "p_1..p_K).")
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
            annotations: Path | None, clip: Path | None, tracks: Path | None, track_classes: str | None,
            csv_out: Path | None, no_progress: bool, **options: Any) -> None:
    """Render a video with every pedestrian's forecast: box colour and label = crossing probability at the
    end of the horizon (green 0, red 1), a chart beside it = the K-frame forecast (with the ground truth
    where the dataset has it); same frame count and size as the source, or a blank canvas where the
    dataset has no video. Your own footage: --clip FILE.mp4 --tracks TRACKS.txt (any tracker's output)."""
    check_outputs(files=[out, csv_out], inputs=[annotations, clip, tracks], runs=[checkpoint])
    from stipgraph import render

    if track_classes is not None and tracks is None:
        raise InputError("--track-classes goes with --tracks (the class column of a tracker's output)")
    if tracks is not None or annotations is not None:
        if dataset or root or video_id:
            given = "--tracks" if tracks is not None else "--annotations"
            raise InputError(f"give either {given} (and --clip) or --dataset, --root and --video, not both")
        if tracks is not None and annotations is not None:
            raise InputError("give --tracks (a tracker's output) or --annotations (JAAD XML), not both")
        if tracks is not None:
            if clip is None:
                raise InputError("--tracks needs --clip FILE.mp4, the video the tracker ran on")
            source = render.tracks_source(tracks, clip, track_classes)
        else:
            source = render.clip_source(annotations, clip)
    else:
        if not (dataset and root and video_id):
            raise InputError("give --dataset, --root and --video, or --clip FILE.mp4 with --tracks TRACKS.txt "
                             "(a tracker's output) for your own video")
        if clip is not None:
            raise InputError("--clip goes with --tracks or --annotations; a dataset's video comes from its root")
        source = render.dataset_source(dataset, root, video_id)
        check_outputs(files=[out, csv_out], inputs=[source.clip])  # the dataset's own video
    if source.missing:
        click.echo(f"inputs the tracks do not have, unknown to the model: {'; '.join(source.missing)}")
    elif source.clip is None:
        click.echo("no video file for these annotations: drawing on a blank canvas (a banner says so)")
    settings = {key: value for key, value in options.items() if value is not None}
    result = render.render(source, checkpoint, out, progress=not no_progress, options=settings, csv_out=csv_out)
    canvas = "blank canvas" if result["blank"] else "video frames"
    click.echo(f"{result['frames']} frames {result['width']}x{result['height']} ({canvas}) written to {out}")
    if csv_out is not None:
        click.echo(f"{result['forecasts']} forecasts (one per frame and track) written to {csv_out}")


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
