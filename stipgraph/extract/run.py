"""A `FeaturesConfig` (dataset root, mode, output, shard) -> a complete, resumable feature cache on disk."""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tqdm import tqdm

from stipgraph.datasets.records import Video
from stipgraph.datasets.registry import get_reader
from stipgraph.errors import InputError
from stipgraph.extract import cache_writer
from stipgraph.extract.cache_writer import FeatureMode, output_errors
from stipgraph.extract.masks import DEFAULT_PEDESTRIAN_MARGIN

MODES = ("geometry", "visual")
RANDOM_ENCODER_SEEDS = {"appearance": 0, "mask": 1}
"""Seeds of the two `random` encoders (test and benchmark runs; nothing to download)."""
MIN_INPUT_SIZE = 32  # ResNet-18 downsamples by 32
VISUAL_OPTIONS = (
    "encoder", "weights", "segmenter", "segmenter_weights", "input_size", "batch_size",
    "pedestrian_margin", "box_descriptors", "three_camera", "camera_views",
)
"""`FeaturesConfig` fields that only mode 'visual' reads; geometry mode refuses them set."""
STIP_OPTIONS = ("three_camera", "camera_views")
"""Visual options that only the STIP dataset has (its side cameras)."""
SLOW_VIDEO_ENV = "STIPGRAPH_TEST_SLOW_VIDEO_SECONDS"
"""Test hook: seconds to sleep after each extracted video, to kill an extraction mid-run in tests."""


@dataclass
class FeaturesConfig:
    """Options of one `stipgraph features` run; `out`, `progress`, `shard` and `offline` do not change
    the content of a video, so they are not part of `config_json`."""

    dataset: str
    root: Path
    out: Path
    mode: str = "geometry"
    split_type: str = "default"
    max_objects: int = 10
    videos: list[str] | None = None  # restrict to these video ids; None means every video
    progress: bool = True
    shard: tuple[int, int] | None = None  # (i, n), 1 <= i <= n: every n-th sorted video from the i-th
    offline: bool = False  # never download weights (STIPGRAPH_OFFLINE=1 does the same)
    # visual mode only (geometry mode refuses them changed from these defaults):
    encoder: str = "imagenet"  # 'imagenet', 'random' or the path of a `stipgraph pretrain` checkpoint
    weights: Path | None = None  # imagenet: the ResNet-18 weights file; None: the torch hub cache
    segmenter: str = "gt"  # 'gt' (annotated boxes), 'maskrcnn' (COCO Mask R-CNN), 'stip' (STIP instance files)
    segmenter_weights: Path | None = None  # maskrcnn: the weights file; None: the torch hub cache
    input_size: int = 224  # side of the square encoder input, pixels
    batch_size: int = 32  # images per encoder forward pass
    pedestrian_margin: float = DEFAULT_PEDESTRIAN_MARGIN  # crop margin around the box, fraction of its size
    box_descriptors: bool = False  # append geometry mode's box descriptors to the pedestrian feature
    three_camera: bool = True  # STIP: side-camera tracks (and maskrcnn objects) join the front graph
    camera_views: dict[str, str] | None = None  # STIP camera suffix -> front/left/right; None: the manifest's


def _check_option_scope(cfg: FeaturesConfig) -> None:
    """Refuse visual options outside mode 'visual' and STIP options outside STIP."""
    defaults = {f.name: f.default for f in dataclasses.fields(FeaturesConfig)}
    changed = [name for name in VISUAL_OPTIONS if getattr(cfg, name) != defaults[name]]
    if cfg.mode != "visual" and changed:
        raise InputError(f"option(s) {', '.join(changed)} apply to mode 'visual' only, not {cfg.mode!r}")
    stip_only = [name for name in STIP_OPTIONS if name in changed]
    if cfg.dataset != "stip" and stip_only:
        raise InputError(f"option(s) {', '.join(stip_only)} apply to the stip dataset only, not {cfg.dataset!r}")


def feature_mode(cfg: FeaturesConfig) -> FeatureMode:
    """The feature mode a configuration asks for; an unknown or unavailable one is an input error."""
    if cfg.mode not in MODES:
        raise InputError(f"unknown mode {cfg.mode!r}; expected one of {list(MODES)}")
    _check_option_scope(cfg)
    if cfg.mode == "geometry":
        from stipgraph.extract import geometry

        return geometry.feature_mode(cfg)
    return visual_mode(cfg)


def _check_visual_options(cfg: FeaturesConfig) -> None:
    """Refuse visual option values that cannot work, before any weights are loaded."""
    from stipgraph.extract.segmenters import SEGMENTERS

    if isinstance(cfg.input_size, bool) or not isinstance(cfg.input_size, int) or cfg.input_size < MIN_INPUT_SIZE:
        raise InputError(f"input_size must be an integer >= {MIN_INPUT_SIZE} pixels, not {cfg.input_size!r}")
    if isinstance(cfg.batch_size, bool) or not isinstance(cfg.batch_size, int) or cfg.batch_size < 1:
        raise InputError(f"batch_size must be a positive integer, not {cfg.batch_size!r}")
    margin = cfg.pedestrian_margin
    if isinstance(margin, bool) or not isinstance(margin, (int, float)) or not (math.isfinite(margin) and margin >= 0):
        raise InputError(f"pedestrian_margin must be a finite number >= 0, not {margin!r}")
    if cfg.weights is not None and cfg.encoder != "imagenet":
        raise InputError(f"weights apply to encoder 'imagenet' only, not {str(cfg.encoder)!r}", cfg.weights)
    if cfg.segmenter not in SEGMENTERS:
        raise InputError(f"unknown segmenter {cfg.segmenter!r}; expected one of {list(SEGMENTERS)}")
    if cfg.segmenter_weights is not None and cfg.segmenter != "maskrcnn":
        raise InputError(f"segmenter_weights apply to segmenter 'maskrcnn' only, not {cfg.segmenter!r}",
                         cfg.segmenter_weights)
    if cfg.segmenter == "stip" and cfg.dataset != "stip":
        raise InputError(f"segmenter 'stip' reads STIP instance files; dataset {cfg.dataset!r} has none "
                         "(use gt or maskrcnn)")


def stip_cameras(cfg: FeaturesConfig) -> dict[str, str]:
    """STIP camera suffix -> view the extraction reads: every camera of `camera_views` (default:
    the manifest's) with `three_camera`, else only the front one."""
    from stipgraph.datasets.manifest import load_manifest

    cameras = dict(load_manifest("stip")["cameras"] if cfg.camera_views is None else cfg.camera_views)
    fronts = [camera for camera, view in cameras.items() if view == "front"]
    if len(fronts) != 1:
        raise InputError(f"camera_views must name exactly one front camera, got {cameras}")
    return cameras if cfg.three_camera else {fronts[0]: "front"}


def video_path_function(cfg: FeaturesConfig) -> Callable[[Video], Path]:
    """Video record -> its (front camera's) video file under the dataset root."""
    root = Path(cfg.root)
    if cfg.dataset == "jaad":
        return lambda video: root / "JAAD_clips" / f"{video.video_id}.mp4"
    if cfg.dataset == "pie":
        from stipgraph.datasets import pie

        return lambda video: pie.video_path(root, video.video_id)
    if cfg.dataset == "stip":
        from stipgraph.datasets import stip

        front = next(camera for camera, view in stip_cameras(cfg).items() if view == "front")
        return lambda video: stip.video_path(root, video.video_id, front)
    raise InputError(f"mode 'visual' does not know where dataset {cfg.dataset!r} keeps its videos")


def visual_mode(cfg: FeaturesConfig) -> FeatureMode:
    """Mode 'visual': the two encoders and the segmenter, loaded once (missing or foreign weights
    are an InputError naming the file, raised before anything is written)."""
    from stipgraph.extract import visual
    from stipgraph.extract.encoders import ROLES, load_encoder
    from stipgraph.extract.segmenters import load_segmenter

    _check_visual_options(cfg)
    if cfg.encoder == "imagenet":  # one set of weights serves both roles
        shared = load_encoder("imagenet", cfg.weights, input_size=cfg.input_size, offline=cfg.offline)
        encoders = {role: shared for role in ROLES}
    else:
        encoders = {
            role: load_encoder(cfg.encoder, role=role, seed=RANDOM_ENCODER_SEEDS[role], input_size=cfg.input_size)
            for role in ROLES
        }
    segmenter = load_segmenter(cfg.segmenter, weights_file=cfg.segmenter_weights, stip_root=cfg.root,
                               **({"offline": cfg.offline} if cfg.segmenter == "maskrcnn" else {}))
    side_views = None
    if cfg.dataset == "stip" and cfg.three_camera:
        side_segmenter = segmenter if cfg.segmenter == "maskrcnn" else None  # gt covers side tracks; stip: front only
        side_views = functools.partial(
            visual.stip_side_views, Path(cfg.root), camera_views=stip_cameras(cfg), segmenter=side_segmenter
        )
    return visual.visual_feature_mode(
        video_path_function(cfg),
        segmenter,
        encoders["appearance"],
        encoders["mask"],
        max_objects=cfg.max_objects,
        batch_size=cfg.batch_size,
        pedestrian_margin=float(cfg.pedestrian_margin),
        box_descriptors=bool(cfg.box_descriptors),
        side_views=side_views,
    )


def reader_options(cfg: FeaturesConfig) -> dict[str, Any]:
    """Keyword arguments of `reader.read_video` beyond (root, video id): STIP's cameras in visual mode."""
    if cfg.mode == "visual" and cfg.dataset == "stip":
        return {"camera_views": stip_cameras(cfg)}
    return {}


def _visual_config(cfg: FeaturesConfig, mode: FeatureMode) -> dict[str, Any]:
    """What visual mode adds to `config_json` beyond the encoder identity: weights (with their
    SHA-256, not their path), preprocessing, batching, box descriptors and the STIP cameras."""
    return {
        "batch_size": int(cfg.batch_size),
        "box_descriptors": bool(cfg.box_descriptors),
        "cameras": stip_cameras(cfg) if cfg.dataset == "stip" else None,
        "preprocessing": mode.preprocessing,
        "weights": mode.weights,
    }


def config_json(cfg: FeaturesConfig, mode: FeatureMode) -> str:
    """The configuration as stored in the cache: everything that changes the content (not the shard)."""
    videos = None if cfg.videos is None else sorted(set(cfg.videos))
    content: dict[str, Any] = {
        "dataset": cfg.dataset,
        "encoder": mode.encoder,
        "max_objects": int(cfg.max_objects),
        "mode": cfg.mode,
        "root": str(Path(cfg.root).resolve()),
        "schema_version": cache_writer.SCHEMA_VERSION,
        "split_type": cfg.split_type,
        "videos": videos,
    }
    if cfg.mode == "visual":
        content["visual"] = _visual_config(cfg, mode)
    return cache_writer.canonical_json(content)


def parse_shard(text: str) -> tuple[int, int]:
    """`"i/n"` (1-based, 1 <= i <= n) -> (i, n); anything else is an input error."""
    try:
        index, count = (int(part) for part in text.split("/"))
    except ValueError:
        raise InputError(f"shard {text!r} is not of the form i/n, e.g. 1/4") from None
    return check_shard((index, count))


def check_shard(shard: tuple[int, int]) -> tuple[int, int]:
    """A valid (i, n) with 1 <= i <= n, or an input error."""
    try:
        index, count = shard
        valid = all(isinstance(v, int) and not isinstance(v, bool) for v in shard) and 1 <= index <= count
    except (TypeError, ValueError):
        valid = False
    if not valid:
        raise InputError(f"shard {shard!r} must be (i, n) with 1 <= i <= n (i/n on the command line)")
    return int(index), int(count)


def shard_videos(video_ids: list[str], shard: tuple[int, int]) -> list[str]:
    """Shard i of n (1-based) of the sorted videos: positions i-1, i-1+n, i-1+2n, ..."""
    index, count = check_shard(shard)
    return sorted(video_ids)[index - 1 :: count]


def _select_videos(cfg: FeaturesConfig, available: list[str]) -> list[str]:
    if cfg.videos is None:
        return sorted(available)
    missing = sorted(set(cfg.videos) - set(available))
    if missing:
        raise InputError(f"no annotations for video(s) {missing[:5]}", cfg.root)
    return sorted(set(cfg.videos))


def _test_delay() -> None:
    value = os.environ.get(SLOW_VIDEO_ENV)
    if value:
        try:
            time.sleep(float(value))
        except ValueError:
            raise InputError(f"{SLOW_VIDEO_ENV}={value!r} is not a number of seconds") from None


def run_features(cfg: FeaturesConfig) -> Path:
    """Extract every selected video (of the shard, if any) into `cfg.out` (+ `.parquet`).

    Each video goes to its own part file first, so an interrupted run keeps the videos it
    finished and a rerun with the same configuration resumes; the cache itself appears only
    once complete. A write that fails (full disk, read-only folder) is one InputError naming
    the path, and leaves an existing cache at `cfg.out` and the finished parts as they were.
    """
    if cfg.max_objects < 0:
        raise InputError(f"max_objects must be >= 0, not {cfg.max_objects}")
    shard = None if cfg.shard is None else check_shard(cfg.shard)
    reader = get_reader(cfg.dataset)
    mode = feature_mode(cfg)
    options = reader_options(cfg)
    available = reader.list_videos(cfg.root)
    if not available:
        raise InputError(f"not a {cfg.dataset} root: no annotation files found; expected {reader.ROOT_LAYOUT}", cfg.root)
    selection = _select_videos(cfg, available)
    if not selection:
        raise InputError("no videos to extract", cfg.root)
    video_ids = selection if shard is None else shard_videos(selection, shard)
    if not video_ids:
        raise InputError(f"shard {shard[0]}/{shard[1]} has no videos: only {len(selection)} are selected", cfg.root)
    splits = reader.read_splits(cfg.root, cfg.split_type)
    content = config_json(cfg, mode)
    digest = cache_writer.config_hash(content)
    out = Path(cfg.out)
    if out.suffix == ".parquet" or out.is_dir():
        raise InputError("the output must be an HDF5 file path such as cache.h5 (its index goes beside it)", out)
    if out.parent.exists() and not out.parent.is_dir():
        raise InputError("is not a folder, so the cache cannot be written in it", out.parent)
    with output_errors(out.parent):
        out.parent.mkdir(parents=True, exist_ok=True)
    with cache_writer.extraction_lock(cache_writer.lock_path(out)):
        with output_errors(cache_writer.parts_dir(out)):
            folder = cache_writer.open_parts(cache_writer.parts_dir(out), content)
        progress = tqdm(
            video_ids, desc=f"features {cfg.dataset}", unit="video", disable=not cfg.progress, file=sys.stderr
        )
        for video_id in progress:
            part = cache_writer.part_path(folder, video_id)
            if part.exists():
                continue
            video = reader.read_video(cfg.root, video_id, **options)
            features = mode.extract_video(video)
            with output_errors(part):
                cache_writer.write_video_part(folder, video, features, mode, digest)
            del video, features  # keep one video in memory, not two, while the next is read
            _test_delay()
        progress.close()
        fps = cache_writer.part_fps(folder, video_ids[0])  # the first video's stands for the dataset's
        info = None if shard is None else cache_writer.shard_info(shard, selection)
        attributes = cache_writer.root_attributes(mode, cfg.dataset, content, fps, shard=info)
        with output_errors(out):
            path, clipped = cache_writer.assemble_cache(folder, out, video_ids, splits, attributes)
    if clipped:
        tqdm.write(f"warning: {clipped} boxes extended past the image and were clipped to it", file=sys.stderr)
    return path
