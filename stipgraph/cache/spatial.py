"""Pedestrian and object boxes (pixels) -> the paper's 8-d spatial vector of their union box."""

from __future__ import annotations

import numpy as np

SPATIAL_FIELDS = ("dx_min", "dy_min", "dx_max", "dy_max", "dx_c", "dy_c", "union_w", "union_h")
"""Object minus pedestrian offsets of the top-left corner, bottom-right corner and centre, then
the union box's width and height; x terms are divided by the image width, y terms by its height."""


def spatial_vector(ped_box: np.ndarray, obj_boxes: np.ndarray, width: float, height: float) -> np.ndarray:
    """The 8-d spatial vector of each (pedestrian, object) pair, as float32 `(N, 8)`.

    `ped_box` is one box `(4,)` shared by all objects or one box per object `(N, 4)`;
    `obj_boxes` is `(N, 4)`; boxes are x1, y1, x2, y2 in pixels.
    """
    ped = np.asarray(ped_box, dtype=np.float64).reshape(-1, 4)  # (1 or N, 4)
    obj = np.asarray(obj_boxes, dtype=np.float64).reshape(-1, 4)  # (N, 4)
    scale = np.array([width, height, width, height], dtype=np.float64)  # (4,)
    corners = (obj - ped) / scale  # (N, 4) dx_min, dy_min, dx_max, dy_max
    centre = ((obj[:, :2] + obj[:, 2:]) - (ped[:, :2] + ped[:, 2:])) / 2 / scale[:2]  # (N, 2)
    union_size = (np.maximum(obj[:, 2:], ped[:, 2:]) - np.minimum(obj[:, :2], ped[:, :2])) / scale[:2]  # (N, 2)
    return np.concatenate([corners, centre, union_size], axis=1).astype(np.float32)


def context_spatial_vectors(boxes: np.ndarray, width: float, height: float) -> np.ndarray:
    """Spatial vector (L, 8) of the pedestrian vs the whole image: the context node's edge input."""
    boxes = np.asarray(boxes, dtype=np.float64)  # (L, 4)
    image = np.tile(np.array([0.0, 0.0, width, height]), (len(boxes), 1))  # (L, 4)
    return spatial_vector(boxes, image, width, height)
