"""Options of `stipgraph features` -> a checked `FeaturesConfig`, the configuration JSON a cache records,
and the share of videos a shard extracts."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from stipgraph.cache.schema import SCHEMA_VERSION
from stipgraph.cache.writer import FeatureMode
from stipgraph.datasets.manifest import load_manifest
from stipgraph.errors import InputError
from stipgraph.extract.choices import MODES, SEGMENTERS
from stipgraph.extract.masks import DEFAULT_PEDESTRIAN_MARGIN
from stipgraph.io import canonical_json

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

@dataclass
class FeaturesConfig:
    """Options of one `stipgraph features` run; `out`, `progress`, `shard`, `offline` and `overwrite` do not
    change the content of a video, so they are not part of `config_json`."""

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
    overwrite: bool = False  # replace a finished cache of another configuration at `out`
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



def check_mode_options(cfg: FeaturesConfig) -> None:
    """An unknown mode, or options of another mode or dataset, is an input error."""
    if cfg.mode not in MODES:
        raise InputError(f"unknown mode {cfg.mode!r}; expected one of {list(MODES)}")
    _check_option_scope(cfg)


def check_visual_options(cfg: FeaturesConfig) -> None:
    """Refuse visual option values that cannot work, before any weights are loaded."""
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
    cameras = dict(load_manifest("stip")["cameras"] if cfg.camera_views is None else cfg.camera_views)
    fronts = [camera for camera, view in cameras.items() if view == "front"]
    if len(fronts) != 1:
        raise InputError(f"camera_views must name exactly one front camera, got {cameras}")
    return cameras if cfg.three_camera else {fronts[0]: "front"}



def front_camera(cfg: FeaturesConfig) -> str | None:
    """The camera whose video a visual extraction decodes for the front view: STIP's front camera
    (of `camera_views`), None for single-camera datasets."""
    if cfg.dataset != "stip":
        return None
    return next(camera for camera, view in stip_cameras(cfg).items() if view == "front")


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
        "schema_version": SCHEMA_VERSION,
        "split_type": cfg.split_type,
        "videos": videos,
    }
    if cfg.mode == "visual":
        content["visual"] = _visual_config(cfg, mode)
    return canonical_json(content)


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


def select_videos(cfg: FeaturesConfig, available: list[str]) -> list[str]:
    """The sorted videos to extract: all available, or those `cfg.videos` names (all must exist)."""
    if cfg.videos is None:
        return sorted(available)
    missing = sorted(set(cfg.videos) - set(available))
    if missing:
        raise InputError(f"no annotations for video(s) {missing[:5]}", cfg.root)
    return sorted(set(cfg.videos))

