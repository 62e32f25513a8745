"""One `Video` record -> geometry-mode features: pedestrian, object and context node arrays."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from stipgraph.datasets.manifest import load_manifest
from stipgraph.datasets.records import OBJECT_KINDS, Track, Video
from stipgraph.errors import InputError
from stipgraph.extract.cache_writer import FeatureMode
from stipgraph.extract.spatial import spatial_vector

if TYPE_CHECKING:
    from stipgraph.extract.run import FeaturesConfig

ENCODER = "geometry-v1"
"""Identity of these features; change it whenever a column's meaning or scaling changes."""

OBJECT_CLASSES = ("person",) + OBJECT_KINDS
"""Object class id = position: 0 any other annotated person, then the non-person object kinds."""

MASK_GRID = 4  # the union box is rasterised into MASK_GRID x MASK_GRID cells
SHORT_LAG_FRAMES = 1  # backward-difference lags of the motion descriptors
LONG_LAG_FRAMES = 5
CENTRE_VELOCITY_CLIP = 2.0  # image sizes per second
SCALE_VELOCITY_CLIP = 4.0  # log box height per second
GAP_CLIP_FRAMES = 30
MIN_BOX_SIDE_PX = 1.0  # floor of box sides inside logarithms

_MOTION = ("cx", "cy", "log_h")
PEDESTRIAN_FIELDS = (
    ("x1", "y1", "x2", "y2", "cx", "cy", "w", "h", "log_aspect", "log_height")
    + tuple(f"vel{SHORT_LAG_FRAMES}_{name}" for name in _MOTION)
    + tuple(f"vel{LONG_LAG_FRAMES}_{name}" for name in _MOTION)
    + ("occlusion=none", "occlusion=part", "occlusion=full", "gap", "bottom_margin")
)
"""Pedestrian node columns (Dp). Coordinates are fractions of the image width (x) or height (y);
log_aspect = log(w/h); log_height = log(h/H); velN_* are backward differences over about N
frames, per second, centre clipped to +-2 image sizes/s and log_h to +-4/s; gap = missing frames
before this box (clipped to 30) / 30, 1 for a track's first box; bottom_margin = (H - y2) / H."""

OBJECT_FIELDS = (
    ("x1", "y1", "x2", "y2")
    + tuple(f"vel{LONG_LAG_FRAMES}_{name}" for name in _MOTION)
    + tuple(f"rel_vel{LONG_LAG_FRAMES}_{name}" for name in _MOTION)
    + tuple(f"mask_{row}_{col}" for row in range(MASK_GRID) for col in range(MASK_GRID))
)
"""Object node columns (Do): the object's normalised box, its own causal velocity, its velocity
minus the pedestrian's, and the fraction of each cell of a 4x4 grid over the union box that the
object box covers (row-major, top row first): the geometry stand-in for the union-box mask."""


@dataclass(frozen=True)
class ContextSpec:
    """How one dataset's `Video.context` (per frame) and `Video.scene` become context columns.

    Categorical codes index a vocabulary (one-hot; -1 means unknown, all zeros); scalars are
    divided by their scale; `person_count_scale` divides the number of annotated person boxes
    in the frame.
    """

    binary: tuple[str, ...] = ()
    categorical: tuple[tuple[str, tuple[str, ...]], ...] = ()
    scalar: tuple[tuple[str, float], ...] = ()
    scene_categorical: tuple[tuple[str, tuple[str, ...]], ...] = ()
    person_count_scale: float = 10.0
    known_flags: tuple[str, ...] = ()

    @property
    def fields(self) -> tuple[str, ...]:
        """Context node columns (Dc), in order."""
        names = list(self.binary)
        for name, vocabulary in self.categorical + self.scene_categorical:
            names += [f"{name}={word}" for word in vocabulary]
        names += [name for name, _ in self.scalar]
        names.append("n_persons")
        names += list(self.known_flags)
        return tuple(names)


def jaad_context_spec() -> ContextSpec:
    """JAAD: traffic flags, traffic light, ego action, road type, person count, known flags."""
    manifest = load_manifest("jaad")
    vocabularies = manifest["vocabularies"]
    return ContextSpec(
        binary=tuple(manifest["binary_traffic_flags"]),
        categorical=tuple((name, tuple(vocabularies[name])) for name in ("traffic_light", "vehicle_action")),
        scene_categorical=(("road_type", tuple(vocabularies["road_type"])),),
        known_flags=("traffic_known", "vehicle_known"),
    )


def manifest_context_spec(dataset: str) -> ContextSpec:
    """A spec from the `context` block of `data_manifest/<dataset>.json`.

    The block holds `binary` (names), `categorical` and `scene_categorical` (name -> vocabulary
    name in `vocabularies`), `scalar` (name -> scale), optional `person_count_scale` and
    `known_flags`: enough for a new dataset to add float context such as OBD speed without code.
    """
    try:
        manifest = load_manifest(dataset)
    except FileNotFoundError:
        manifest = {}
    block = manifest.get("context")
    if block is None:
        raise InputError(
            f"no context specification for dataset {dataset!r}: add a `context` block to its "
            "data manifest or an entry to CONTEXT_SPECS in stipgraph/extract/geometry.py"
        )
    vocabularies = manifest.get("vocabularies", {})
    return ContextSpec(
        binary=tuple(block.get("binary", ())),
        categorical=tuple((name, tuple(vocabularies[v])) for name, v in block.get("categorical", {}).items()),
        scalar=tuple((name, float(scale)) for name, scale in block.get("scalar", {}).items()),
        scene_categorical=tuple(
            (name, tuple(vocabularies[v])) for name, v in block.get("scene_categorical", {}).items()
        ),
        person_count_scale=float(block.get("person_count_scale", 10.0)),
        known_flags=tuple(block.get("known_flags", ())),
    )


CONTEXT_SPECS = {"jaad": jaad_context_spec}
"""Datasets whose context spec is written out in code; others come from their manifest."""


def context_spec(dataset: str) -> ContextSpec:
    """The context spec of one dataset."""
    builder = CONTEXT_SPECS.get(dataset)
    return builder() if builder is not None else manifest_context_spec(dataset)


def backward_velocity(frames: np.ndarray, values: np.ndarray, lag_frames: int, fps: float) -> np.ndarray:
    """Per-second change of `values` (L, K) since the latest box at least `lag_frames` earlier.

    Causal: row l uses rows j <= l only. Where no box is that old the track's first box is used;
    the first box itself has velocity 0.
    """
    frames = np.asarray(frames, dtype=np.int64)  # (L,)
    earlier = np.maximum(np.searchsorted(frames, frames - lag_frames, side="right") - 1, 0)  # (L,)
    elapsed_frames = (frames - frames[earlier]).astype(np.float64)[:, None]  # (L, 1)
    change = values - values[earlier]  # (L, K)
    velocity = np.divide(change, elapsed_frames, out=np.zeros_like(change), where=elapsed_frames > 0)
    return velocity * fps


def box_motion(
    frames: np.ndarray, boxes: np.ndarray, lag_frames: int, fps: float, width: int, height: int
) -> np.ndarray:
    """Clipped backward velocities (L, 3) of the box centre (image sizes/s) and log height (1/s)."""
    boxes = np.asarray(boxes, dtype=np.float64)  # (L, 4)
    centre = (boxes[:, :2] + boxes[:, 2:]) / 2 / np.array([width, height])  # (L, 2)
    log_h = np.log(np.maximum(boxes[:, 3] - boxes[:, 1], MIN_BOX_SIDE_PX))[:, None]  # (L, 1)
    velocity = backward_velocity(frames, np.concatenate([centre, log_h], axis=1), lag_frames, fps)  # (L, 3)
    clip = np.array([CENTRE_VELOCITY_CLIP, CENTRE_VELOCITY_CLIP, SCALE_VELOCITY_CLIP])
    return np.clip(velocity, -clip, clip)


def pedestrian_features(
    frames: np.ndarray, boxes: np.ndarray, occlusion: np.ndarray, width: int, height: int, fps: float
) -> np.ndarray:
    """Pedestrian node features (L, Dp) of one track; see `PEDESTRIAN_FIELDS`."""
    frames = np.asarray(frames, dtype=np.int64)  # (L,)
    boxes = np.asarray(boxes, dtype=np.float64)  # (L, 4)
    scale = np.array([width, height, width, height], dtype=np.float64)
    normalised = boxes / scale  # (L, 4)
    centre = (normalised[:, :2] + normalised[:, 2:]) / 2  # (L, 2)
    size = normalised[:, 2:] - normalised[:, :2]  # (L, 2)
    side_px = np.maximum(boxes[:, 2:] - boxes[:, :2], MIN_BOX_SIDE_PX)  # (L, 2) w, h
    log_aspect = np.log(side_px[:, 0] / side_px[:, 1])[:, None]
    log_height = np.log(side_px[:, 1] / height)[:, None]
    short = box_motion(frames, boxes, SHORT_LAG_FRAMES, fps, width, height)  # (L, 3)
    long = box_motion(frames, boxes, LONG_LAG_FRAMES, fps, width, height)  # (L, 3)
    occlusion_onehot = np.eye(3)[np.clip(np.asarray(occlusion, dtype=np.int64), 0, 2)]  # (L, 3)
    missing = np.diff(frames, prepend=frames[:1] - 1 - GAP_CLIP_FRAMES) - 1  # (L,)
    gap = (np.minimum(missing, GAP_CLIP_FRAMES) / GAP_CLIP_FRAMES)[:, None]
    bottom_margin = (1.0 - normalised[:, 3])[:, None]
    columns = [normalised, centre, size, log_aspect, log_height, short, long, occlusion_onehot, gap, bottom_margin]
    return np.concatenate(columns, axis=1).astype(np.float32)


@dataclass(frozen=True)
class NodeTable:
    """Every box of a video that can be an object node, sorted by frame (R rows)."""

    frames: np.ndarray  # (R,) int64
    boxes: np.ndarray  # (R, 4) float64 pixels
    motion: np.ndarray  # (R, 3) float64 causal velocity of the box's own track
    owner: np.ndarray  # (R,) int64: index into video.tracks, or len(tracks) + index into objects
    object_class: np.ndarray  # (R,) int16


def _object_class(track: Track, video: Video) -> int:
    if track.kind not in OBJECT_KINDS:
        message = f"object kind {track.kind!r} is not one of {list(OBJECT_KINDS)}"
        raise InputError(message, record=f"{video.video_id} object {track.track_id}")
    return OBJECT_CLASSES.index(track.kind)


def build_node_table(video: Video) -> NodeTable:
    """All person boxes (class 0, whatever their kind) and non-person object boxes of a video."""
    sources = [(track, 0) for track in video.tracks] + [(obj, _object_class(obj, video)) for obj in video.objects]
    if not sources:
        empty = np.zeros(0, dtype=np.int64)
        return NodeTable(empty, np.zeros((0, 4)), np.zeros((0, 3)), empty, np.zeros(0, dtype=np.int16))
    frames = np.concatenate([np.asarray(t.frames, dtype=np.int64) for t, _ in sources])
    boxes = np.concatenate([np.asarray(t.boxes, dtype=np.float64).reshape(-1, 4) for t, _ in sources])
    motion = np.concatenate(
        [
            box_motion(t.frames, t.boxes, LONG_LAG_FRAMES, video.fps, video.width, video.height).reshape(-1, 3)
            for t, _ in sources
        ]
    )
    owner = np.concatenate([np.full(t.n_frames, i, dtype=np.int64) for i, (t, _) in enumerate(sources)])
    object_class = np.concatenate([np.full(t.n_frames, c, dtype=np.int16) for t, c in sources])
    order = np.argsort(frames, kind="stable")
    return NodeTable(frames[order], boxes[order], motion[order], owner[order], object_class[order])


def select_objects(
    table: NodeTable, track_index: int, frames: np.ndarray, boxes: np.ndarray, max_objects: int
) -> tuple[np.ndarray, np.ndarray]:
    """Object rows of each box of one track: the `max_objects` nearest by centre distance.

    Returns `(box_index (M,), table_row (M,))` grouped by box and, within a box, ordered by
    distance, ties broken by table row (reader order). The track's own boxes are excluded.
    """
    frames = np.asarray(frames, dtype=np.int64)  # (L,)
    first = np.searchsorted(table.frames, frames, side="left")  # (L,)
    counts = np.searchsorted(table.frames, frames, side="right") - first  # (L,)
    box_index = np.repeat(np.arange(len(frames)), counts)  # (P,) all same-frame pairs
    within = np.arange(len(box_index)) - np.repeat(np.cumsum(counts) - counts, counts)
    row = first[box_index] + within  # (P,)
    keep = table.owner[row] != track_index
    box_index, row = box_index[keep], row[keep]
    ped = np.asarray(boxes, dtype=np.float64)[box_index]
    obj = table.boxes[row]
    distance = np.hypot(*(((obj[:, :2] + obj[:, 2:]) - (ped[:, :2] + ped[:, 2:])) / 2).T)  # (P,) pixels
    order = np.lexsort((row, distance, box_index))
    box_index, row = box_index[order], row[order]
    group_start = np.searchsorted(box_index, box_index, side="left")
    keep = np.arange(len(box_index)) - group_start < max_objects
    return box_index[keep], row[keep]


def union_mask(ped_boxes: np.ndarray, obj_boxes: np.ndarray, grid: int = MASK_GRID) -> np.ndarray:
    """Fraction of each cell of a grid x grid raster of the union box covered by the object box.

    `(M, grid * grid)` row-major, top row first. A union of zero width (height) counts the
    object as covering the whole column (row) extent.
    """
    ped = np.asarray(ped_boxes, dtype=np.float64).reshape(-1, 4)
    obj = np.asarray(obj_boxes, dtype=np.float64).reshape(-1, 4)
    low = np.minimum(ped[:, :2], obj[:, :2])  # (M, 2) union x1, y1
    high = np.maximum(ped[:, 2:], obj[:, 2:])  # (M, 2) union x2, y2
    steps = np.linspace(0.0, 1.0, grid + 1)  # (G+1,)
    edges = low[:, :, None] + (high - low)[:, :, None] * steps  # (M, 2, G+1)
    overlap = np.minimum(obj[:, 2:, None], edges[:, :, 1:]) - np.maximum(obj[:, :2, None], edges[:, :, :-1])
    cell = edges[:, :, 1:] - edges[:, :, :-1]  # (M, 2, G)
    cover = np.divide(np.maximum(overlap, 0.0), cell, out=np.ones_like(cell), where=cell > 0)  # (M, 2, G)
    return (cover[:, 1, :, None] * cover[:, 0, None, :]).reshape(len(obj), grid * grid)


def extract_track(video: Video, track_index: int, table: NodeTable, max_objects: int) -> dict[str, Any]:
    """Arrays of one person track as docs/cache.md lays them out (labels included as targets)."""
    track = video.tracks[track_index]
    frames = np.asarray(track.frames, dtype=np.int32)  # (L,)
    boxes = np.asarray(track.boxes, dtype=np.float32).reshape(-1, 4)  # (L, 4)
    pedestrian = pedestrian_features(frames, boxes, track.occlusion, video.width, video.height, video.fps)
    box_index, row = select_objects(table, track_index, frames, boxes, max_objects)  # (M,), (M,)
    ped_boxes = boxes.astype(np.float64)[box_index]  # (M, 4)
    obj_boxes = table.boxes[row]  # (M, 4)
    scale = np.array([video.width, video.height, video.width, video.height], dtype=np.float64)
    ped_motion = box_motion(frames, boxes, LONG_LAG_FRAMES, video.fps, video.width, video.height)[box_index]
    object_features = np.concatenate(
        [obj_boxes / scale, table.motion[row], table.motion[row] - ped_motion, union_mask(ped_boxes, obj_boxes)], axis=1
    ).astype(np.float32)  # (M, Do)
    offsets = np.zeros(len(frames) + 1, dtype=np.int64)
    np.cumsum(np.bincount(box_index, minlength=len(frames)), out=offsets[1:])
    return {
        "frames": frames,
        "boxes": boxes,
        "pedestrian": pedestrian,
        "object_offsets": offsets,
        "object_features": object_features.reshape(-1, len(OBJECT_FIELDS)),
        "object_spatial": spatial_vector(ped_boxes, obj_boxes, video.width, video.height).reshape(-1, 8),
        "object_class": table.object_class[row].astype(np.int16),
        "labels": {name: np.asarray(values, dtype=np.int8) for name, values in track.behaviour.items()},
    }


def _frame_values(video: Video, name: str) -> np.ndarray:
    values = video.context.get(name)
    if values is None:
        raise InputError(f"frame context has no {name!r}", record=video.video_id)
    values = np.asarray(values)
    if values.shape != (video.n_frames,):
        message = f"frame context {name!r} has shape {values.shape}, expected ({video.n_frames},)"
        raise InputError(message, record=video.video_id)
    return values


def _onehot(codes: np.ndarray, vocabulary: tuple[str, ...], name: str, video: Video) -> np.ndarray:
    codes = np.asarray(codes, dtype=np.int64)
    if np.any(codes >= len(vocabulary)) or np.any(codes < -1):
        raise InputError(f"{name} code outside -1..{len(vocabulary) - 1}", record=video.video_id)
    return (codes[:, None] == np.arange(len(vocabulary))).astype(np.float64)


def context_features(video: Video, spec: ContextSpec) -> np.ndarray:
    """Context node features (n_frames, Dc) of every video frame; see `ContextSpec.fields`."""
    n_frames = video.n_frames
    columns = [_frame_values(video, name).astype(np.float64)[:, None] for name in spec.binary]
    columns += [_onehot(_frame_values(video, name), vocabulary, name, video) for name, vocabulary in spec.categorical]
    for name, vocabulary in spec.scene_categorical:
        code = np.full(n_frames, int(video.scene.get(name, -1)))
        columns.append(_onehot(code, vocabulary, name, video))
    columns += [_frame_values(video, name).astype(np.float64)[:, None] / scale for name, scale in spec.scalar]
    person_frames = [np.asarray(track.frames, dtype=np.int64) for track in video.tracks]
    persons = np.bincount(np.concatenate(person_frames + [np.zeros(0, dtype=np.int64)]), minlength=n_frames)
    columns.append(persons[:n_frames, None] / spec.person_count_scale)
    columns += [_frame_values(video, name).astype(np.float64)[:, None] for name in spec.known_flags]
    return np.concatenate(columns, axis=1).astype(np.float32).reshape(n_frames, len(spec.fields))


def extract_video(video: Video, cfg: FeaturesConfig) -> dict[str, Any]:
    """Geometry features of one video: `{"context": (n_frames, Dc), "tracks": {id: arrays}}`."""
    table = build_node_table(video)
    tracks = {track.track_id: extract_track(video, i, table, cfg.max_objects) for i, track in enumerate(video.tracks)}
    return {"context": context_features(video, context_spec(cfg.dataset)), "tracks": tracks}


def feature_mode(cfg: FeaturesConfig) -> FeatureMode:
    """What geometry mode contributes to a cache: identity, column names and the extractor."""
    return FeatureMode(
        name="geometry",
        encoder=ENCODER,
        weights="none",
        preprocessing={},
        pedestrian_fields=PEDESTRIAN_FIELDS,
        object_fields=OBJECT_FIELDS,
        context_fields=context_spec(cfg.dataset).fields,
        object_classes=OBJECT_CLASSES,
        extract_video=lambda video: extract_video(video, cfg),
    )
