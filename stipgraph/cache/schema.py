"""The cache layout as constants and pure functions: schema version, array dtypes, index columns,
field names, digests of arrays and attributes, file names. Writer, reader, check and merge share them."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any, Sequence

import h5py
import numpy as np
import pyarrow as pa

from stipgraph.io import canonical_json

SCHEMA = "stipgraph-cache"
SCHEMA_VERSION = 3

ORIENTATION_FIELDS = ("pose_front", "pose_back", "pose_left", "pose_right")
"""JAAD's four body-orientation flags, as the camera sees the pedestrian."""
APPEARANCE_FIELDS = (
    "clothes_below_knee", "clothes_upper_light", "clothes_upper_dark", "clothes_lower_light", "clothes_lower_dark",
    "backpack", "bag_hand", "bag_elbow", "bag_shoulder", "bag_left_side", "bag_right_side", "cap", "hood",
    "sunglasses", "umbrella", "phone", "baby", "object", "stroller_cart", "bicycle_motorcycle",
)  # fmt: skip
"""JAAD's other 20 per-box appearance flags (clothes, bags, accessories, what the pedestrian carries)."""
APPEARANCE_GROUPS = {"orientation": ORIENTATION_FIELDS, "appearance": APPEARANCE_FIELDS}
"""Optional per-box input groups of a track: dataset name -> its flag columns, values 1 / 0 / -1 (unknown)."""
APPEARANCE_DTYPE = np.int8

TRACK_ARRAYS = {
    "frames": np.int32,  # (L,)
    "boxes": np.float32,  # (L, 4)
    "pedestrian": np.float32,  # (L, Dp)
    "object_offsets": np.int64,  # (L+1,)
    "object_features": np.float32,  # (M, Do)
    "object_spatial": np.float32,  # (M, 8)
    "object_class": np.int16,  # (M,)
}
"""Datasets of `/videos/<video>/tracks/<track>/` and their dtypes (labels/ come on top)."""
LABEL_DTYPE = np.int8

INDEX_SCHEMA = pa.schema(
    [
        ("video", pa.string()),
        ("track", pa.string()),
        ("kind", pa.string()),
        ("split", pa.string()),
        ("first_frame", pa.int32()),
        ("last_frame", pa.int32()),
        ("n_frames", pa.int32()),
        ("crosses", pa.bool_()),
        ("crossing_onset", pa.int32()),
        ("crossing", pa.int8()),
        ("crossing_point", pa.int32()),
        ("crossing_point_index", pa.int32()),
        ("decision_point", pa.int32()),
        ("old_id", pa.string()),
    ]
)
"""Columns of `X.parquet`, one row per track; `crossing_onset` is the only nullable one."""

ARRAY_DIGESTS = "array_sha256"
"""Attribute of a video group (`context`) and of each track group (its arrays, `labels/<name>`
included): JSON object, array name -> `array_digest` of the array."""
VIDEO_DIGEST = "sha256"
"""Attribute of a video group: `video_digest`, which chains the array digests into one value."""
ATTRIBUTES_DIGEST = "attributes_sha256"
"""Root attribute: `attributes_digest` of the other root attributes."""
UNCHAINED_ROOT_ATTRIBUTES = (ATTRIBUTES_DIGEST, "index_sha256", "complete")
"""Root attributes `attributes_sha256` leaves out: itself, and two that are checked on their own."""

JSON_ATTRIBUTES = (
    "preprocessing",
    "spatial_fields",
    "pedestrian_fields",
    "context_fields",
    "object_fields",
    "object_classes",
    "config_json",
    "videos",
    "shard",
    "appearance_groups",
    "orientation_fields",
    "appearance_fields",
)
"""Root attributes stored as JSON text; `FeatureCache.attrs` holds them decoded."""
HDF5_ERRORS = (OSError, RuntimeError, KeyError, ValueError, TypeError, AttributeError)
"""What h5py raises on a damaged file (a failed filter, a bad object header, a link to nothing:
`Group.items()` then gives None)."""


def config_hash(config_json: str) -> str:
    """First 16 hex digits of the SHA-256 of the configuration JSON."""
    return hashlib.sha256(config_json.encode("utf-8")).hexdigest()[:16]


def array_digest(values: np.ndarray) -> str:
    """SHA-256 of `<dtype.str>|<shape as a JSON list>|` followed by the array's C-order bytes."""
    values = np.ascontiguousarray(values)
    digest = hashlib.sha256(f"{values.dtype.str}|{canonical_json(list(values.shape))}|".encode("ascii"))
    digest.update(values.data)
    return digest.hexdigest()


def _attribute_record(attrs: h5py.AttributeManager, exclude: Sequence[str] = ()) -> dict[str, list]:
    """Attributes as `{name: [dtype.str, value]}`: typed, so an int that became a float differs."""
    record = {}
    for name in sorted(attrs):
        if name not in exclude:
            value = np.asarray(attrs[name])
            record[name] = [value.dtype.str, value.tolist()]
    return record


def video_digest(group: h5py.Group, video_id: str) -> str:
    """SHA-256 of the canonical JSON of a video's id, its attributes (but `sha256`) and every track
    group's attributes; these hold the array digests, so the value covers every array of the video."""
    payload = {
        "attrs": _attribute_record(group.attrs, exclude=(VIDEO_DIGEST,)),
        "tracks": {track_id: _attribute_record(node.attrs) for track_id, node in group["tracks"].items()},
        "video": video_id,
    }
    return hashlib.sha256(canonical_json(payload).encode("utf-8")).hexdigest()


def attributes_digest(attrs: h5py.AttributeManager) -> str:
    """SHA-256 of the canonical JSON of the typed root attributes but `UNCHAINED_ROOT_ATTRIBUTES`."""
    record = _attribute_record(attrs, exclude=UNCHAINED_ROOT_ATTRIBUTES)
    return hashlib.sha256(canonical_json(record).encode("utf-8")).hexdigest()


def is_true(value: Any) -> bool:
    """An attribute that is the boolean True (h5py gives numpy booleans)."""
    return isinstance(value, (bool, np.bool_)) and bool(value)


def index_path(out: Path) -> Path:
    """`X.parquet` beside `X.h5`."""
    return Path(out).with_suffix(".parquet")



def video_record(video: str, track: str | None = None) -> str:
    """The record name of a video (or one of its tracks) in error messages."""
    return f"videos/{video}" if track is None else f"videos/{video}/tracks/{track}"
