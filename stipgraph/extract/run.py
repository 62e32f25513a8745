"""A `FeaturesConfig` (dataset root, mode, output) -> a complete, resumable feature cache on disk."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from stipgraph.datasets.registry import get_reader
from stipgraph.errors import InputError
from stipgraph.extract import cache_writer
from stipgraph.extract.cache_writer import FeatureMode

MODES = ("geometry", "visual")


@dataclass
class FeaturesConfig:
    """Options of one `stipgraph features` run; `out` and `progress` do not change the content."""

    dataset: str
    root: Path
    out: Path
    mode: str = "geometry"
    split_type: str = "default"
    max_objects: int = 10
    videos: list[str] | None = None  # restrict to these video ids; None means every video
    progress: bool = True


def feature_mode(cfg: FeaturesConfig) -> FeatureMode:
    """The feature mode a configuration asks for; an unknown or unavailable one is an input error."""
    if cfg.mode == "geometry":
        from stipgraph.extract import geometry

        return geometry.feature_mode(cfg)
    if cfg.mode == "visual":
        raise InputError("mode 'visual' is not available yet; use --mode geometry")
    raise InputError(f"unknown mode {cfg.mode!r}; expected one of {list(MODES)}")


def config_json(cfg: FeaturesConfig, mode: FeatureMode) -> str:
    """The configuration as stored in the cache: everything that changes the content."""
    videos = None if cfg.videos is None else sorted(set(cfg.videos))
    return cache_writer.canonical_json(
        {
            "dataset": cfg.dataset,
            "encoder": mode.encoder,
            "max_objects": int(cfg.max_objects),
            "mode": cfg.mode,
            "root": str(Path(cfg.root).resolve()),
            "schema_version": cache_writer.SCHEMA_VERSION,
            "split_type": cfg.split_type,
            "videos": videos,
        }
    )


def _select_videos(cfg: FeaturesConfig, available: list[str]) -> list[str]:
    if cfg.videos is None:
        return sorted(available)
    missing = sorted(set(cfg.videos) - set(available))
    if missing:
        raise InputError(f"no annotations for video(s) {missing[:5]}", cfg.root)
    return sorted(set(cfg.videos))


def run_features(cfg: FeaturesConfig) -> Path:
    """Extract every selected video into `cfg.out` (+ `.parquet`) and return the cache path.

    Each video goes to its own part file first, so an interrupted run keeps the videos it
    finished and a rerun with the same configuration resumes; the cache itself appears only
    once complete.
    """
    if cfg.max_objects < 0:
        raise InputError(f"max_objects must be >= 0, not {cfg.max_objects}")
    reader = get_reader(cfg.dataset)
    mode = feature_mode(cfg)
    video_ids = _select_videos(cfg, reader.list_videos(cfg.root))
    if not video_ids:
        raise InputError("no videos to extract", cfg.root)
    splits = reader.read_splits(cfg.root, cfg.split_type)
    content = config_json(cfg, mode)
    digest = cache_writer.config_hash(content)
    out = Path(cfg.out)
    if out.suffix == ".parquet" or out.is_dir():
        raise InputError("the output must be an HDF5 file path such as cache.h5 (its index goes beside it)", out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with cache_writer.extraction_lock(cache_writer.lock_path(out)):
        folder = cache_writer.open_parts(cache_writer.parts_dir(out), content)
        progress = tqdm(
            video_ids, desc=f"features {cfg.dataset}", unit="video", disable=not cfg.progress, file=sys.stderr
        )
        for video_id in progress:
            if cache_writer.part_path(folder, video_id).exists():
                continue
            video = reader.read_video(cfg.root, video_id)
            cache_writer.write_video_part(folder, video, mode.extract_video(video), mode, digest)
        progress.close()
        fps = cache_writer.part_fps(folder, video_ids[0])  # the first video's stands for the dataset's
        attributes = cache_writer.root_attributes(mode, cfg.dataset, content, fps)
        path, clipped = cache_writer.assemble_cache(folder, out, video_ids, splits, attributes)
    if clipped:
        tqdm.write(f"warning: {clipped} boxes extended past the image and were clipped to it", file=sys.stderr)
    return path

