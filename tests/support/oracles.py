"""The oracles of the fuzz tests: what a reader's result (records, splits or an error) must satisfy, a
judge that runs one reader call under a time limit, and a sandbox that restores mutated files."""

from __future__ import annotations

import math
import os
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from stipgraph.cache.schema import APPEARANCE_GROUPS
from stipgraph.datasets.records import BEHAVIOUR_NAMES, OBJECT_KINDS, TRACK_KINDS
from stipgraph.errors import InputError
from support.nasty import FRAME_ATTRIBUTES


def _in_vocab(value: int, name: str, manifest: Mapping[str, Any] | None, unknown: bool = False) -> bool:
    """Whether an encoded value is an index of its vocabulary, an ignored value, or -1 where `unknown`."""
    if unknown and value == -1:
        return True
    if manifest is None:
        return True
    if name in manifest.get("binary_traffic_flags", ()):
        return value in (0, 1)
    if name not in manifest.get("vocabularies", {}):
        return True
    ignored = manifest.get("ignored_values", {}).get(name, {}).values()
    return 0 <= value < len(manifest["vocabularies"][name]) or value in ignored


def _appearance_problems(track: Any, name: str, length: int) -> list[str]:
    """A track's appearance: nothing, or the 24 flags as (L,) int8 of 1 / 0 / -1, each box known in all or none."""
    appearance = getattr(track, "appearance", {})
    if not appearance:
        return []
    if sorted(appearance) != sorted(APPEARANCE_GROUPS["orientation"] + APPEARANCE_GROUPS["appearance"]):
        return [f"{name}: appearance flags {sorted(appearance)[:3]}... are not the 24 of the schema"]
    values = [np.asarray(v) for v in appearance.values()]
    if any(v.shape != (length,) or v.dtype != np.int8 for v in values):
        return [f"{name}: an appearance flag is not ({length},) int8"]
    stacked = np.stack(values, axis=1)
    if not np.isin(stacked, (-1, 0, 1)).all():
        return [f"{name}: appearance values other than 1, 0, -1"]
    if np.any((stacked < 0).any(axis=1) != (stacked < 0).all(axis=1)):
        return [f"{name}: a box partly unknown"]
    return []


def _track_problems(
    track: Any, video: Any, kinds: Sequence[str], manifest: Mapping[str, Any] | None, person: bool
) -> list[str]:
    name = f"track {track.track_id!r}"
    problems: list[str] = []
    if not isinstance(track.track_id, str) or not track.track_id:
        problems.append(f"{name}: id is not a non-empty string")
    if track.kind not in kinds:
        problems.append(f"{name}: kind {track.kind!r} not in {list(kinds)}")
    frames, boxes, occlusion = (np.asarray(a) for a in (track.frames, track.boxes, track.occlusion))
    length = len(frames)
    if frames.ndim != 1 or not np.issubdtype(frames.dtype, np.integer):
        return problems + [f"{name}: frames are not a 1-D integer array ({frames.dtype}, {frames.shape})"]
    if length and (frames.min() < 0 or frames.max() >= video.n_frames):
        problems.append(f"{name}: frames outside [0, {video.n_frames})")
    if length > 1 and not np.all(np.diff(frames) > 0):
        problems.append(f"{name}: frames not strictly increasing")
    if boxes.shape != (length, 4) or not np.issubdtype(boxes.dtype, np.floating):
        return problems + [f"{name}: boxes shape {boxes.shape} dtype {boxes.dtype}, expected ({length}, 4) floats"]
    if not np.all(np.isfinite(boxes)):
        problems.append(f"{name}: non-finite box coordinate")
    else:
        x1, y1, x2, y2 = boxes.T
        if np.any(x1 < 0) or np.any(y1 < 0) or np.any(x2 > video.width) or np.any(y2 > video.height):
            problems.append(f"{name}: box outside the {video.width}x{video.height} image")
        if np.any(x2 < x1) or np.any(y2 < y1):
            problems.append(f"{name}: box with x2 < x1 or y2 < y1")
    if occlusion.shape != (length,) or (length and (occlusion.min() < 0 or occlusion.max() > 2)):
        problems.append(f"{name}: occlusion not ({length},) values 0..2")
    for label, values in track.behaviour.items():
        values = np.asarray(values)
        if person and label not in BEHAVIOUR_NAMES:
            problems.append(f"{name}: unknown behaviour {label!r}")
        if values.shape != (length,) or not np.issubdtype(values.dtype, np.integer):
            problems.append(f"{name}: behaviour {label} shape {values.shape} dtype {values.dtype}")
        elif not all(_in_vocab(int(v), label, manifest) for v in np.unique(values)):
            problems.append(f"{name}: behaviour {label} value out of range")
    problems += _appearance_problems(track, name, length)
    for label, value in track.attributes.items():
        if isinstance(value, bool) or not isinstance(value, (int, float, str, np.integer, np.floating)):
            problems.append(f"{name}: attribute {label} has type {type(value).__name__}")
        elif isinstance(value, (float, np.floating)) and not math.isfinite(value):
            problems.append(f"{name}: attribute {label} is {value}")
        elif isinstance(value, (int, np.integer)):
            if label in FRAME_ATTRIBUTES and not (value == -1 or 0 <= value < video.n_frames):
                problems.append(f"{name}: attribute {label} = {value} is not -1 or a frame")
            elif label == "crossing" and value not in (-1, 0, 1):
                problems.append(f"{name}: attribute crossing = {value}")
            elif label in ("num_lanes", "group_size") and value < 0:
                problems.append(f"{name}: attribute {label} = {value} is negative")
            elif not _in_vocab(int(value), label, manifest):
                problems.append(f"{name}: attribute {label} = {value} out of range")
    return problems


def video_problems(video: Any, manifest: Mapping[str, Any] | None = None) -> list[str]:
    """Everything wrong with one `Video` record (empty when valid); vocabulary-coded values are
    checked against `manifest` when given."""
    problems: list[str] = []
    for field_name in ("n_frames", "width", "height"):
        value = getattr(video, field_name)
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
            return [f"{field_name} = {value!r} is not a positive integer"]
    if not (isinstance(video.fps, (int, float)) and math.isfinite(video.fps) and video.fps > 0):
        problems.append(f"fps = {video.fps!r}")
    if not isinstance(video.clipped_boxes, int) or video.clipped_boxes < 0:
        problems.append(f"clipped_boxes = {video.clipped_boxes!r}")
    ids = [track.track_id for track in video.tracks]
    if len(set(ids)) != len(ids):
        problems.append("duplicate track ids")
    for track in video.tracks:
        problems += _track_problems(track, video, TRACK_KINDS, manifest, person=True)
    for track in video.objects:
        problems += _track_problems(track, video, OBJECT_KINDS, manifest, person=False)
    for name, values in video.context.items():
        values = np.asarray(values)
        if values.shape != (video.n_frames,):
            problems.append(f"context {name}: shape {values.shape}, expected ({video.n_frames},)")
        elif not np.all(np.isfinite(values.astype(np.float64))):
            problems.append(f"context {name}: non-finite value")
        elif values.size and name.endswith("_known") and not set(np.unique(values).tolist()) <= {0, 1}:
            problems.append(f"context {name}: values other than 0/1")
        elif values.size and not all(_in_vocab(int(v), name, manifest) for v in np.unique(values)):
            problems.append(f"context {name}: value out of range")
    for name, value in video.scene.items():
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            problems.append(f"scene {name} = {value!r}")
        elif not _in_vocab(int(value), name, manifest, unknown=True):
            problems.append(f"scene {name} = {value!r}")
    return problems


def error_problems(error: BaseException, path: Any) -> list[str]:
    """Everything wrong with a rejection of the file `path`: it must be an InputError whose message
    is one line and names that file."""
    if not isinstance(error, InputError):
        return [f"{type(error).__name__} instead of InputError: {str(error)[:200]}"]
    message = str(error)
    problems = []
    if "\n" in message or "\r" in message or not message.isprintable():
        problems.append(f"message is not one printable line: {message[:200]!r}")
    if str(path) not in message:
        problems.append(f"message does not name {path}: {message[:200]!r}")
    if len(message) > 2000:
        problems.append(f"message is {len(message)} characters long")
    return problems


def split_problems(splits: Any, videos: Sequence[str], split_names: Sequence[str]) -> list[str]:
    """Everything wrong with a video -> split map: keys must be known videos, values known splits."""
    if not isinstance(splits, dict):
        return [f"splits are a {type(splits).__name__}, not a dict"]
    known = set(videos)
    problems = [f"unknown video {key!r}" for key in splits if key not in known]
    problems += [f"{key!r} in unknown split {value!r}" for key, value in splits.items() if value not in split_names]
    return problems[:5]


class Hang(BaseException):
    """Raised inside a reader that ran past its time limit (a BaseException, so no reader swallows it)."""


@dataclass
class Outcome:
    """How one reader call on one mutated file went."""

    status: str  # "parsed", "rejected" (a clean InputError) or "failed"
    problems: list[str] = field(default_factory=list)
    seconds: float = 0.0


def judge(
    read: Callable[[], Any],
    path: str | Path,
    check: Callable[[Any], list[str]],
    timeout: float = 10.0,
) -> Outcome:
    """Call `read()` on a mutated `path`: it must return a result `check` finds nothing wrong with, or
    raise a clean InputError naming `path`; anything else, or running past `timeout` seconds, fails.

    In the main thread a SIGALRM interrupts a reader that hangs in Python code; one stuck inside a
    single C call is caught when that call returns."""
    use_alarm = threading.current_thread() is threading.main_thread() and hasattr(signal, "setitimer")

    def on_alarm(signum: int, frame: Any) -> None:
        raise Hang(f"no result after {timeout} s")

    previous = signal.signal(signal.SIGALRM, on_alarm) if use_alarm else None
    start = time.perf_counter()
    try:
        if use_alarm:
            signal.setitimer(signal.ITIMER_REAL, timeout)
        try:
            result = read()
        finally:
            if use_alarm:
                signal.setitimer(signal.ITIMER_REAL, 0)
    except Hang as error:
        return Outcome("failed", [f"hang: {error}"], time.perf_counter() - start)
    except Exception as error:  # the point of the oracle: any exception type is judged, not propagated
        problems = error_problems(error, path)
        return Outcome("failed" if problems else "rejected", problems, time.perf_counter() - start)
    finally:
        if use_alarm:
            signal.signal(signal.SIGALRM, previous)
    seconds = time.perf_counter() - start
    if seconds > timeout:
        return Outcome("failed", [f"hang: took {seconds:.1f} s"], seconds)
    problems = check(result)
    return Outcome("failed" if problems else "parsed", problems, seconds)


class Sandbox:
    """A writable stand-in for a read-only dataset root: a tree of symlinks to its files, in which
    one file at a time is replaced by mutated bytes and then restored."""

    def __init__(self, source: str | Path, dest: str | Path):
        self.source = Path(source).resolve()
        self.root = Path(dest)
        for folder, _, files in os.walk(self.source):
            relative = Path(folder).relative_to(self.source)
            (self.root / relative).mkdir(parents=True, exist_ok=True)
            for name in files:
                os.symlink(Path(folder) / name, self.root / relative / name)

    def write(self, relative: str | Path, data: bytes) -> Path:
        """Replace one file (relative to the root) by `data`; returns its path in the sandbox."""
        path = self.root / relative
        if path.is_symlink() or path.exists():
            path.unlink()
        path.write_bytes(data)
        return path

    def restore(self, relative: str | Path) -> None:
        """Put the original file back (or remove the path if the source has no such file)."""
        path = self.root / relative
        if path.is_symlink() or path.exists():
            path.unlink()
        if (self.source / relative).exists():
            os.symlink(self.source / relative, path)
