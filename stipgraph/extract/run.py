"""A `FeaturesConfig` (dataset root, mode, output, shard) -> a complete, resumable feature cache on disk."""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from stipgraph.cache.lock import extraction_lock, lock_path
from stipgraph.cache.schema import config_hash
from stipgraph.cache.writer import (
    FeatureMode,
    VideoPart,
    assemble_cache,
    check_cache_out,
    open_parts,
    output_errors,
    part_fps,
    part_path,
    parts_dir,
    refuse_other_finished_cache,
    root_attributes,
    shard_info,
    write_video_part,
)
from stipgraph.datasets.registry import get_reader
from stipgraph.errors import InputError
from stipgraph.extract.appearance import group_arrays
from stipgraph.extract.config import (
    FeaturesConfig,
    check_mode_options,
    check_visual_options,
    check_shard,
    config_json,
    reader_options,
    select_videos,
    shard_videos,
)

SLOW_VIDEO_ENV = "STIPGRAPH_TEST_SLOW_VIDEO_SECONDS"
"""Test hook: seconds to sleep after each extracted video, to kill an extraction mid-run in tests."""


def feature_mode(cfg: FeaturesConfig) -> FeatureMode:
    """The feature mode a configuration asks for; an unknown or unavailable one is an input error.

    Visual mode is imported only when asked for: it loads torch, torchvision and OpenCV.
    """
    check_mode_options(cfg)
    if cfg.mode == "geometry":
        from stipgraph.extract import geometry

        return geometry.feature_mode(cfg)
    from stipgraph.extract import visual

    return visual.feature_mode(cfg)


def track_index_row(video_id: str, track: Any) -> dict[str, Any]:
    """The index row of one reader `Track` (without its split): extent and targets."""
    frames = np.asarray(track.frames, dtype=np.int64)
    attributes = track.attributes or {}
    cross = track.behaviour.get("cross") if track.kind == "beh" else None
    crossing_frames = frames[np.asarray(cross) == 1] if cross is not None else frames[:0]
    crossing_point = int(attributes.get("crossing_point", -1))
    hits = np.flatnonzero(frames == crossing_point) if crossing_point >= 0 else []
    return {
        "video": video_id,
        "track": track.track_id,
        "kind": track.kind,
        "first_frame": int(frames[0]) if len(frames) else -1,
        "last_frame": int(frames[-1]) if len(frames) else -1,
        "n_frames": int(len(frames)),
        "crosses": bool(len(crossing_frames)),
        "crossing_onset": int(crossing_frames[0]) if len(crossing_frames) else None,
        "crossing": int(attributes.get("crossing", -1)),
        "crossing_point": crossing_point,
        "crossing_point_index": int(hits[0]) if len(hits) else -1,
        "decision_point": int(attributes.get("decision_point", -1)),
        "old_id": track.old_id or "",
    }




def video_part(video: Any) -> VideoPart:
    """What the cache records of a reader `Video` besides its arrays: its size, rate and index rows."""
    return VideoPart(video_id=video.video_id, n_frames=int(video.n_frames), width=int(video.width),
                     height=int(video.height), fps=float(video.fps), clipped_boxes=int(video.clipped_boxes),
                     rows=tuple(track_index_row(video.video_id, track) for track in video.tracks))


def appearance_notes(reader: Any, root: Path, video_ids: list[str]) -> tuple[tuple[str, ...], list[str]]:
    """The appearance groups a root gives the cache, and the lines that say what is unknown: a JAAD
    root without `annotations_appearance/` (an older copy) gives none, a missing file in the folder
    leaves that video's tracks unknown. Readers without appearance (PIE, STIP) give none, silently."""
    if not hasattr(reader, "appearance_groups"):
        return (), []
    groups = tuple(reader.appearance_groups(root))
    if not groups:
        return (), [(f"note: {root} has no annotations_appearance/ folder: the cache holds no orientation or "
                     "appearance groups (appearance_groups = [])")]
    missing = reader.missing_appearance(root, video_ids)
    if missing:
        return groups, [(f"note: {len(missing)} of {len(video_ids)} videos have no file in "
                         f"{Path(root) / 'annotations_appearance'} (the first: {missing[0]}): their tracks' "
                         "orientation and appearance are unknown")]
    return groups, []


def _test_delay() -> None:
    value = os.environ.get(SLOW_VIDEO_ENV)
    if value:
        try:
            time.sleep(float(value))
        except ValueError:
            raise InputError(f"{SLOW_VIDEO_ENV}={value!r} is not a number of seconds") from None


def refuse_missing_clips(reader: Any, root: Path, video_ids: list[str]) -> None:
    """Visual mode decodes the videos: a root with none of their clips (annotations alone, such as the bundled
    JAAD set) is one line saying so and what to do, before any weights are loaded or downloaded."""
    paths = [Path(reader.video_path(root, video_id)) for video_id in video_ids]
    if paths and not any(path.is_file() for path in paths):
        raise InputError(f"--mode visual decodes the videos, and none of the {len(paths)} clips is here (e.g. "
                         f"{paths[0]}); use --mode geometry for the annotations alone, or write a synthetic dataset "
                         "with clips: stipgraph synth --format jaad --out DIR, then --root DIR (docs/visual.md)", root)


def run_features(cfg: FeaturesConfig) -> Path:
    """Extract every selected video (of the shard, if any) into `cfg.out` (+ `.parquet`).

    Each video goes to its own part file first, so an interrupted run keeps the videos it
    finished and a rerun with the same configuration resumes; the cache itself appears only
    once complete. A write that fails (full disk, read-only folder) is one InputError naming
    the path, and leaves an existing cache at `cfg.out` and the finished parts as they were.
    """
    if cfg.max_objects < 0:
        raise InputError(f"max_objects must be >= 0, not {cfg.max_objects}")
    check_cache_out(cfg.out)
    shard = None if cfg.shard is None else check_shard(cfg.shard)
    reader = get_reader(cfg.dataset)
    check_mode_options(cfg)
    options = reader_options(cfg)
    available = reader.list_videos(cfg.root)
    if not available:
        raise InputError(f"not a {cfg.dataset} root: no annotation files found; expected {reader.ROOT_LAYOUT}", cfg.root)
    selection = select_videos(cfg, available)
    if not selection:
        raise InputError("no videos to extract", cfg.root)
    video_ids = selection if shard is None else shard_videos(selection, shard)
    if not video_ids:
        raise InputError(f"shard {shard[0]}/{shard[1]} has no videos: only {len(selection)} are selected", cfg.root)
    if cfg.mode == "visual":
        check_visual_options(cfg)  # the options' own errors first, then whether the clips they read are there
        refuse_missing_clips(reader, cfg.root, video_ids)
    mode = feature_mode(cfg)  # after the checks above: visual mode may download encoder weights
    splits = reader.read_splits(cfg.root, cfg.split_type)
    content = config_json(cfg, mode)
    digest = config_hash(content)
    out = Path(cfg.out)
    if out.suffix == ".parquet" or out.is_dir():
        raise InputError("the output must be an HDF5 file path such as cache.h5 (its index goes beside it)", out)
    if out.parent.exists() and not out.parent.is_dir():
        raise InputError("is not a folder, so the cache cannot be written in it", out.parent)
    with output_errors(out.parent):
        out.parent.mkdir(parents=True, exist_ok=True)
    groups, notes = appearance_notes(reader, cfg.root, video_ids)
    for line in notes:
        tqdm.write(line, file=sys.stdout)  # stdout: a failing run still ends in one line on stderr
    with extraction_lock(lock_path(out)):
        if not cfg.overwrite:
            refuse_other_finished_cache(out, content)
        with output_errors(parts_dir(out)):
            folder = open_parts(parts_dir(out), content, groups)
        progress = tqdm(
            video_ids, desc=f"features {cfg.dataset}", unit="video", disable=not cfg.progress, file=sys.stderr
        )
        for video_id in progress:
            part = part_path(folder, video_id)
            if part.exists():
                continue
            video = reader.read_video(cfg.root, video_id, **options)
            features = mode.extract_video(video)
            for track in video.tracks:
                features["tracks"][track.track_id].update(group_arrays(track, groups))
            with output_errors(part):
                write_video_part(folder, video_part(video), features, mode, digest, groups)
            del video, features  # keep one video in memory, not two, while the next is read
            _test_delay()
        progress.close()
        fps = part_fps(folder, video_ids[0])  # the first video's stands for the dataset's
        info = None if shard is None else shard_info(shard, selection)
        attributes = root_attributes(mode, cfg.dataset, content, fps, shard=info, groups=groups)
        with output_errors(out):
            path, clipped = assemble_cache(folder, out, video_ids, splits, attributes)
    if clipped:
        tqdm.write(f"warning: {clipped} boxes extended past the image and were clipped to it", file=sys.stderr)
    return path
