"""Frames, boxes and object masks -> encoder-ready square images: pedestrian crops, union-box masks, frame context.

Coordinates are pixels, x1, y1, x2, y2 with x2, y2 exclusive edges; pixel (row j, column i)
covers [i, i+1) x [j, j+1). A mask is stored cropped to its own pixel box: a `(h, w)` bool
array plus the `(x, y)` origin of its top-left pixel, so masks of side views can sit at
negative or beyond-width x on a wider canvas. Masks keep no appearance: they are 0/255 in all
three channels, resized with area averaging (soft edges on shrinking, exact repetition on
integer enlargement).
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import cv2
import numpy as np

DEFAULT_PEDESTRIAN_MARGIN = 0.1
"""Context margin added on each side of a pedestrian box, as a fraction of its width/height."""


def pixel_bounds(box: np.ndarray) -> tuple[int, int, int, int]:
    """Integer pixel extent `(x0, y0, x1, y1)` (x1, y1 exclusive) of every pixel a box touches; at least 1x1."""
    x1, y1, x2, y2 = (float(v) for v in np.asarray(box, dtype=np.float64).reshape(4))
    x0, y0 = math.floor(x1), math.floor(y1)
    return x0, y0, max(math.ceil(x2), x0 + 1), max(math.ceil(y2), y0 + 1)


def box_mask(box: np.ndarray) -> tuple[np.ndarray, tuple[int, int]]:
    """A filled-box mask: `(h, w)` all True over the box's pixel extent, and its origin."""
    x0, y0, x1, y1 = pixel_bounds(box)
    return np.ones((y1 - y0, x1 - x0), dtype=bool), (x0, y0)


def tight_mask(full_mask: np.ndarray) -> tuple[np.ndarray, tuple[int, int], np.ndarray] | None:
    """A full-image mask `(H, W)` -> its crop to the set pixels, origin and box; None if empty.

    The box is `[x_min, y_min, x_max + 1, y_max + 1]` float32 (inclusive extents made exclusive).
    """
    full_mask = np.asarray(full_mask, dtype=bool)
    rows, columns = np.flatnonzero(full_mask.any(axis=1)), np.flatnonzero(full_mask.any(axis=0))
    if len(rows) == 0:
        return None
    y0, y1, x0, x1 = int(rows[0]), int(rows[-1]) + 1, int(columns[0]), int(columns[-1]) + 1
    box = np.array([x0, y0, x1, y1], dtype=np.float32)
    return full_mask[y0:y1, x0:x1].copy(), (x0, y0), box


def union_box(first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """The smallest box enclosing both boxes, float32 `(4,)`."""
    a = np.asarray(first, dtype=np.float64).reshape(4)
    b = np.asarray(second, dtype=np.float64).reshape(4)
    return np.concatenate([np.minimum(a[:2], b[:2]), np.maximum(a[2:], b[2:])]).astype(np.float32)


def paste_mask(
    canvas: np.ndarray, canvas_origin: tuple[int, int], mask: np.ndarray, origin: tuple[int, int]
) -> np.ndarray:
    """OR `mask` (placed at `origin`) into `canvas` (placed at `canvas_origin`), in place, clipped to it."""
    height, width = canvas.shape[:2]
    dx, dy = origin[0] - canvas_origin[0], origin[1] - canvas_origin[1]
    x0, y0 = max(dx, 0), max(dy, 0)
    x1, y1 = min(dx + mask.shape[1], width), min(dy + mask.shape[0], height)
    if x1 > x0 and y1 > y0:
        canvas[y0:y1, x0:x1] |= mask[y0 - dy : y1 - dy, x0 - dx : x1 - dx]
    return canvas


def _to_image(binary: np.ndarray, size: int) -> np.ndarray:
    grey = binary.astype(np.uint8) * np.uint8(255)  # (h, w)
    if grey.shape != (size, size):
        grey = cv2.resize(grey, (size, size), interpolation=cv2.INTER_AREA)
    return np.repeat(grey[:, :, None], 3, axis=2)  # (size, size, 3)


def region_mask_image(
    masks: Iterable[tuple[np.ndarray, tuple[int, int]]], region: np.ndarray, size: int
) -> np.ndarray:
    """The union of `masks` (each `(mask, origin)`) inside `region`, as a `(size, size, 3)` uint8 image."""
    x0, y0, x1, y1 = pixel_bounds(region)
    canvas = np.zeros((y1 - y0, x1 - x0), dtype=bool)  # (h, w) the region's pixels
    for mask, origin in masks:
        paste_mask(canvas, (x0, y0), mask, origin)
    return _to_image(canvas, size)


def union_mask_image(
    ped_box: np.ndarray, obj_box: np.ndarray, mask: np.ndarray, origin: tuple[int, int], size: int
) -> np.ndarray:
    """The object's binary mask cropped to the union box of pedestrian and object, `(size, size, 3)` uint8."""
    return region_mask_image([(mask, origin)], union_box(ped_box, obj_box), size)


def context_mask_image(
    masks: Iterable[tuple[np.ndarray, tuple[int, int]]], canvas_box: np.ndarray, size: int
) -> np.ndarray:
    """Frame context: the union of every object mask of a frame over the canvas (the whole image, or
    all views side by side), `(size, size, 3)` uint8."""
    return region_mask_image(masks, canvas_box, size)


def pedestrian_crop(
    frame: np.ndarray, box: np.ndarray, size: int, margin: float = DEFAULT_PEDESTRIAN_MARGIN
) -> np.ndarray:
    """The pedestrian box grown by `margin` of its width/height on each side, clipped to the image,
    cut from `frame` `(H, W, 3)` and resized to `(size, size, 3)` uint8 (aspect not kept)."""
    height, width = frame.shape[:2]
    x1, y1, x2, y2 = (float(v) for v in np.asarray(box, dtype=np.float64).reshape(4))
    grow_x, grow_y = margin * max(x2 - x1, 0.0), margin * max(y2 - y1, 0.0)
    grown = np.array([x1 - grow_x, y1 - grow_y, x2 + grow_x, y2 + grow_y])
    x0, y0, x3, y3 = pixel_bounds(grown)
    x0, y0 = min(max(x0, 0), width - 1), min(max(y0, 0), height - 1)
    x3, y3 = min(max(x3, x0 + 1), width), min(max(y3, y0 + 1), height)
    crop = frame[y0:y3, x0:x3]
    shrinking = crop.shape[0] > size or crop.shape[1] > size
    interpolation = cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR
    return np.ascontiguousarray(cv2.resize(crop, (size, size), interpolation=interpolation))
