"""Stage-one commands: features, synth, pretrain, check-cache, merge-cache (parse -> config -> run -> print)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import click

from stipgraph.commands.common import check_outputs, guarded
from stipgraph.datasets.registry import DATASETS
from stipgraph.errors import InputError
from stipgraph.extract.choices import MODES, SEGMENTERS


@click.command()
@click.option("--dataset", type=click.Choice(DATASETS), required=True, help="Dataset format of ROOT.")
@click.option("--root", type=click.Path(path_type=Path), default=None,
              help="Dataset root folder (or --sample when you have none).")
@click.option("--sample", is_flag=True,
              help="No dataset at hand: extract the JAAD annotations bundled with stipgraph (jaad) or a small "
                   "synthetic dataset in the real format, generated beside --out (stip, pie).")
@click.option("--out", type=click.Path(path_type=Path), required=True, help="Cache to write (X.h5, plus X.parquet).")
@click.option(
    "--mode",
    type=click.Choice(MODES),
    default="geometry",
    show_default=True,
    help="geometry: from annotations alone; visual: from video frames.",
)
@click.option("--split-type", default="default", show_default=True, help="Which split_ids folder assigns splits.")
@click.option("--max-objects", type=click.IntRange(1, 64), default=10, show_default=True, help="Object nodes per frame.")
@click.option("--shard", default=None, metavar="I/N",
              help="Extract only the I-th of N deterministic shares of the videos (join with merge-cache).")
@click.option("--no-progress", is_flag=True, help="Hide the per-video progress bar.")
@click.option("--overwrite", is_flag=True,
              help="Replace a finished cache of another configuration at --out (without: refused, one line).")
@click.option("--encoder", default=None, metavar="imagenet|random|FILE",
              help="[visual] Frozen ResNet-18 weights: imagenet (torchvision IMAGENET1K_V1: from --weights or the "
                   "torch hub cache, downloaded there by torchvision when missing unless --offline), random (fixed "
                   "seeds; tests only), or a checkpoint written by stipgraph pretrain.  [default: imagenet]")
@click.option("--offline", is_flag=True, default=None,
              help="Never download weights (as STIPGRAPH_OFFLINE=1): missing weights are one error naming the file.")
@click.option("--weights", type=click.Path(path_type=Path), default=None, metavar="FILE",
              help="[visual] The ImageNet weights file resnet18-f37072fd.pth [default: "
                   "$TORCH_HOME/hub/checkpoints/resnet18-f37072fd.pth].")
@click.option("--segmenter", type=click.Choice(SEGMENTERS), default=None,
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
    overwrite: bool,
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
    from stipgraph.cache.writer import check_cache_out
    from stipgraph.extract.config import FeaturesConfig, parse_shard
    from stipgraph.extract.run import run_features

    check_outputs(files=[check_cache_out(out)])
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
        overwrite=overwrite,
        shard=None if shard is None else parse_shard(shard),
        **{name: value for name, value in visual_options.items() if value is not None},
    )
    path = run_features(config)
    click.echo(f"wrote {path} and {path.with_suffix('.parquet')}")



@click.command()
@click.option("--dataset", type=click.Choice(DATASETS), required=True)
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
@click.option("--segmenter", type=click.Choice(SEGMENTERS), default="gt", show_default=True)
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

    check_outputs(folders=[options["out"]])
    path = run_pretrain(PretrainConfig(progress=not no_progress, **options))
    click.echo(f"wrote {path}")


@click.command("check-cache")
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


@click.command("merge-cache")
@click.option("--out", type=click.Path(path_type=Path), required=True, help="Merged cache to write.")
@click.argument("shards", nargs=-1, required=True, type=click.Path(path_type=Path))
@guarded
def merge_cache_command(out: Path, shards: tuple[Path, ...]) -> None:
    """Join the caches of `features --shard i/n` runs into one cache."""
    from stipgraph.cache.merge import merge_caches
    from stipgraph.cache.schema import index_path

    inputs = [path for shard in shards for path in (shard, index_path(shard))]
    check_outputs(files=[out, index_path(out)], inputs=inputs)  # merge_caches refuses an out that is not X.h5
    path = merge_caches(list(shards), out)
    click.echo(f"merged {len(shards)} shards into {path}")


@click.command()
@click.option("--format", "dataset_format", type=click.Choice(DATASETS), required=True,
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

    check_outputs(folders=[out])
    root = generate(dataset_format, out, videos=videos, seed=seed, frames=frames,
                    write_videos=not no_video, overwrite=overwrite)
    click.echo(f"wrote a synthetic {dataset_format} dataset to {root}")
