"""STIP's instance masks: run-length codes <-> binary masks, and a sequence's per-frame instance files ->
masks and boxes by class (what the `stip` segmenter of visual mode reads)."""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

import numpy as np

from stipgraph.datasets.manifest import load_manifest
from stipgraph.datasets.parsing import show
from stipgraph.datasets.stip import MAX_IMAGE_SIDE, MAX_MASK_PIXELS, NAME, load_npy
from stipgraph.errors import InputError


def rle_encode(mask: np.ndarray) -> dict:
    """COCO uncompressed RLE `{'size': [h, w], 'counts': [...]}` of a 2-D mask (column-major runs)."""
    mask = np.asarray(mask).astype(bool)
    if mask.ndim != 2:
        raise ValueError("mask must be 2-D")
    flat = mask.T.reshape(-1)
    changes = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    bounds = np.concatenate([[0], changes, [flat.size]])
    counts = np.diff(bounds).tolist()
    if flat.size and flat[0]:
        counts = [0] + counts
    return {"size": [int(mask.shape[0]), int(mask.shape[1])], "counts": [int(c) for c in counts]}


def rle_to_string(counts: list[int]) -> str:
    """COCO's compressed text form of RLE counts (what pycocotools writes as bytes)."""
    out = []
    for index, count in enumerate(counts):
        value = int(count) - (int(counts[index - 2]) if index > 2 else 0)
        more = True
        while more:
            chunk = value & 0x1F
            value >>= 5
            more = value != -1 if chunk & 0x10 else value != 0
            if more:
                chunk |= 0x20
            out.append(chr(chunk + 48))
    return "".join(out)


def rle_from_string(text: str | bytes) -> list[int]:
    """Inverse of `rle_to_string`."""
    if isinstance(text, bytes):
        text = text.decode("ascii")
    counts: list[int] = []
    position = 0
    while position < len(text):
        value, shift, more = 0, 0, True
        while more:
            if position >= len(text):
                raise ValueError("truncated RLE string")
            chunk = ord(text[position]) - 48
            if not 0 <= chunk < 64 or len(counts) > MAX_MASK_PIXELS:
                raise ValueError(f"character {show(text[position])} is not RLE text")
            value |= (chunk & 0x1F) << shift
            more = bool(chunk & 0x20)
            position += 1
            shift += 5
            if not more and chunk & 0x10:
                value |= -1 << shift
        if len(counts) > 2:
            value += counts[-2]
        counts.append(value)
    return counts


def rle_decode(rle: dict) -> np.ndarray:
    """(h, w) bool mask of a COCO RLE dict with list or compressed counts."""
    if not isinstance(rle, dict) or "size" not in rle or "counts" not in rle:
        raise ValueError("RLE must be a dict with size and counts")
    size = rle["size"]
    if (not isinstance(size, (list, tuple)) or len(size) != 2
            or not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= 0 for v in size)):
        raise ValueError(f"RLE size {show(size)} is not [height, width]")
    height, width = int(size[0]), int(size[1])
    if height > MAX_IMAGE_SIDE or width > MAX_IMAGE_SIDE or height * width > MAX_MASK_PIXELS:
        raise ValueError(f"RLE size {height}x{width} is too large")
    counts = rle["counts"]
    if isinstance(counts, (str, bytes)):
        counts = rle_from_string(counts)
    if not isinstance(counts, (list, tuple, np.ndarray)):
        raise ValueError(f"RLE counts are {type(counts).__name__}")
    counts = np.asarray(counts)
    if counts.size and (counts.dtype.kind not in "iu" or counts.min() < 0):
        raise ValueError("RLE counts must be non-negative integers")
    if int(counts.sum()) != height * width:
        raise ValueError(f"RLE counts sum to {int(counts.sum())}, not {height}x{width}")
    values = np.arange(len(counts)) % 2 == 1
    flat = np.repeat(values, counts.astype(np.int64))
    return flat.reshape(width, height).T.copy()


def _instance_folder(root: Path, seq: str) -> Path:
    return Path(root) / seq / "instances" / f"{seq}_{load_manifest(NAME)['front_camera']}.mkv"


def _instance_file(root: Path, seq: str, frame: int, suffix: str) -> Path:
    folder = _instance_folder(root, seq)
    number = frame + 1
    if folder.is_dir():
        for segment in sorted(p for p in folder.iterdir() if p.is_dir()):
            for name in (f"{number:010d}_{suffix}.npy", f"{number}_{suffix}.npy"):
                if (segment / name).exists():
                    return segment / name
    raise InputError(f"no instance file for frame {frame} (file number {number})", folder)


def instance_frames(root: Path, seq: str) -> list[int]:
    """0-based 20 fps frames that have an instance file."""
    folder = _instance_folder(root, seq)
    if not folder.is_dir():
        return []
    frames = set()
    for path in folder.glob("*/*_segm.npy"):
        stem = path.name[: -len("_segm.npy")]
        if stem.isascii() and stem.isdigit():  # '²' is a digit int() refuses
            frames.add(int(stem) - 1)
    return sorted(frames)


def class_group(class_id: int) -> str | None:
    """The object group (vehicle, road_user, environment, pedestrian) of a Mapillary class, or None."""
    for group, members in load_manifest(NAME)["object_groups"].items():
        if class_id in members:
            return group
    return None


def _per_class(array: np.ndarray, path: Path) -> list:
    n_classes = len(load_manifest(NAME)["mapillary_instance_classes"])
    if array.ndim != 1 or len(array) != n_classes:
        raise InputError(f"array has shape {array.shape}, expected ({n_classes},) one entry per class", path)
    return list(array)


def read_instances(
    root: Path, seq: str, frame: int, classes: Iterable[int] | None = None
) -> list[tuple[int, np.ndarray]]:
    """Instance masks of one 0-based 20 fps front frame as (Mapillary class id, (h, w) bool mask).

    `classes` keeps only those ids (default: every class with instances).
    """
    path = _instance_file(root, seq, frame, "segm")
    wanted = None if classes is None else set(int(c) for c in classes)
    result = []
    for class_id, entry in enumerate(_per_class(load_npy(path), path)):
        if wanted is not None and class_id not in wanted:
            continue
        if entry is None:
            continue
        if isinstance(entry, dict):
            entry = [entry]
        if not isinstance(entry, (list, tuple)):
            raise InputError(f"entry is {type(entry).__name__}, not a list of RLE masks", path, f"class {class_id}")
        for index, rle in enumerate(entry):
            try:
                mask = rle_decode(rle)
            except ValueError as error:
                raise InputError(str(error), path, f"class {class_id} instance {index}") from None
            result.append((class_id, mask))
    return result


def read_instance_boxes(root: Path, seq: str, frame: int) -> list[tuple[int, np.ndarray]]:
    """Instance boxes of one front frame as (class id, (n, 4) float x_min, y_min, x_max, y_max)."""
    path = _instance_file(root, seq, frame, "box")
    result = []
    for class_id, entry in enumerate(_per_class(load_npy(path), path)):
        boxes = np.asarray([] if entry is None else entry, dtype=np.float64)
        if boxes.size == 0:
            continue
        if boxes.ndim != 2 or boxes.shape[1] < 4 or not np.isfinite(boxes[:, :4]).all():
            raise InputError(f"boxes have shape {boxes.shape} or non-finite values", path, f"class {class_id}")
        result.append((class_id, boxes[:, :4]))
    return result
