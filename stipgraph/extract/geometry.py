"""One `Video` record -> geometry-mode features: pedestrian, object and context node arrays."""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from stipgraph.cache.spatial import spatial_vector
from stipgraph.cache.writer import FeatureMode
from stipgraph.datasets.manifest import load_manifest
from stipgraph.datasets.records import OBJECT_KINDS, Track, Video
from stipgraph.errors import InputError
from stipgraph.extract.config import FeaturesConfig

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
OBD_SPEED_SCALE_KMH = 50.0  # PIE context scales: km/h, km/h per second, degrees per second
OBD_ACCELERATION_SCALE = 10.0
HEADING_RATE_SCALE = 30.0
EGO_CONTEXT_CLIP = 3.0  # scaled ego-motion rates are clipped to +-3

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
    in the frame. `derive`, if set, computes per-frame arrays from the whole video that are
    looked up before `Video.context` (so it can replace a reader's array by a causal version).
    `inputs` names the per-frame arrays `derive` reads; `passive` and `passive_scene` the values
    the dataset's reader records that no column reads (the online predictor accepts and ignores
    them, and refuses any other name).
    """

    binary: tuple[str, ...] = ()
    categorical: tuple[tuple[str, tuple[str, ...]], ...] = ()
    scalar: tuple[tuple[str, float], ...] = ()
    scene_categorical: tuple[tuple[str, tuple[str, ...]], ...] = ()
    person_count_scale: float = 10.0
    known_flags: tuple[str, ...] = ()
    derive: Callable[[Video], dict[str, np.ndarray]] | None = None  # extra (or replaced) per-frame values
    lookback: Callable[[float], int] | None = None  # fps -> earlier frames `derive` reads for one frame's values
    inputs: tuple[str, ...] = ()
    passive: tuple[str, ...] = ()
    passive_scene: tuple[str, ...] = ()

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
        passive_scene=("time_of_day", "weather", "location"),
    )


def pie_context_spec() -> ContextSpec:
    """PIE: traffic flags and light, causal ego action and ego motion, person count, known flags.

    Traffic (what pedestrian and driver respond to), from the reader's summary of the objects
    annotated at that frame: `ped_crossing`, `ped_sign`, `stop_sign`, one-hot `traffic_light`
    (n/a, red, green, yellow). Ego vehicle (its yielding or turning), from OBD: `obd_speed`
    (km/h / 50) and, from `ego_motion_context` over a trailing window, `obd_acceleration`
    (km/h per s / 10), `heading_rate` (degrees per s / 30) and one-hot `vehicle_action`
    re-derived causally (the reader's own looks half a second ahead, so it is not used). Left
    out: latitude, longitude, absolute heading and yaw (they name the place, not the
    situation), GPS speed (a copy of OBD speed), accX/Y/Z, gyroX/Y/Z, pitch and roll (units not
    documented; speed and heading changes carry the ego motion in known units).
    """
    manifest = load_manifest("pie")
    vocabularies = manifest["vocabularies"]
    inputs = ("obd_speed", "heading_angle")
    return ContextSpec(
        binary=("ped_crossing", "ped_sign", "stop_sign"),
        categorical=tuple((name, tuple(vocabularies[name])) for name in ("traffic_light", "vehicle_action")),
        scalar=(
            ("obd_speed", OBD_SPEED_SCALE_KMH),
            ("obd_acceleration", OBD_ACCELERATION_SCALE),
            ("heading_rate", HEADING_RATE_SCALE),
        ),
        known_flags=("traffic_known", "vehicle_known"),
        derive=ego_motion_context,
        lookback=ego_motion_lookback,
        inputs=inputs,
        passive=tuple(name for name in manifest["obd_fields"].values() if name not in inputs),
    )


def stip_context_spec() -> ContextSpec:
    """STIP: only the number of annotated persons in the frame (every camera).

    The reader's two per-frame arrays describe the annotation process, not the scene, so
    neither is used: `annotated` marks the hand-annotated 2 fps key frames (labels of the
    other frames are copied from them, so it tracks how labels were made), and `segment` is the
    ordinal of the segment of interest the frame lies in (an arbitrary number; the segments are
    the stretches the annotators chose, so nearly every target frame lies in one). STIP has no
    traffic or ego-vehicle annotation.
    """
    return ContextSpec(passive=("annotated", "segment"), passive_scene=("segments",))


def manifest_context_spec(dataset: str) -> ContextSpec:
    """A spec from the `context` block of `data_manifest/<dataset>.json`.

    The block holds `binary` (names), `categorical` and `scene_categorical` (name -> vocabulary
    name in `vocabularies`), `scalar` (name -> scale), optional `person_count_scale`,
    `known_flags`, `passive` and `passive_scene`: enough for a new dataset to add float context such as OBD speed without code.
    """
    manifest = _manifest(dataset)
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
        passive=tuple(block.get("passive", ())),
        passive_scene=tuple(block.get("passive_scene", ())),
    )


def _manifest(dataset: str) -> dict:
    try:
        return load_manifest(dataset)
    except FileNotFoundError:
        return {}


CONTEXT_SPECS: dict[str, Callable[[], ContextSpec]] = {
    "jaad": jaad_context_spec,
    "pie": pie_context_spec,
    "stip": stip_context_spec,
}
"""Datasets whose context spec is written out in code (used unless their manifest has a `context` block)."""


def context_spec(dataset: str) -> ContextSpec:
    """The context spec of one dataset: its manifest's `context` block, else `CONTEXT_SPECS`."""
    builder = CONTEXT_SPECS.get(dataset)
    if builder is not None and "context" not in _manifest(dataset):
        return builder()
    return manifest_context_spec(dataset)


def _trailing_change(
    values: np.ndarray, known: np.ndarray, lag: int, fps: float, wrap: float | None = None
) -> np.ndarray:
    """Per-second change of `values` (n,) since `lag` frames earlier (the first frame while none
    is that old); 0 where either end is unknown. With `wrap`, differences are taken modulo it
    into [-wrap/2, wrap/2) (angles)."""
    index = np.arange(len(values))
    earlier = np.maximum(index - lag, 0)
    change = values - values[earlier]
    if wrap is not None:
        change = (change + wrap / 2) % wrap - wrap / 2
    elapsed = (index - earlier) / fps
    valid = (elapsed > 0) & (known > 0) & (known[earlier] > 0)
    return np.divide(change, elapsed, out=np.zeros(len(values)), where=valid)


def ego_motion_lookback(fps: float) -> int:
    """Frames back `ego_motion_context` reads for one frame: twice the manifest's `window_s` at `fps`."""
    window_s = load_manifest("pie")["vehicle_action_thresholds"]["window_s"]
    return 2 * max(1, int(round(window_s * fps)))


def ego_motion_context(video: Video) -> dict[str, np.ndarray]:
    """Causal ego-motion arrays of a PIE video from OBD speed (km/h) and heading (degrees).

    Over the trailing window of the PIE manifest's `vehicle_action_thresholds` (twice
    `window_s`, the span of the reader's centred window): `obd_acceleration` (km/h per s) and
    `heading_rate` (degrees per s), each clipped to 3 times its scale; `vehicle_action` with the
    reader's thresholds applied to them (stopped below `stopped_kmh`; accelerating or
    decelerating beyond `change_kmh_per_s`; else moving_slow / moving_fast around `slow_kmh`),
    -1 (unknown) where OBD has no record.
    """
    manifest = load_manifest("pie")
    thresholds = manifest["vehicle_action_thresholds"]
    words = manifest["vocabularies"]["vehicle_action"]
    speed = _frame_values(video, "obd_speed").astype(np.float64)
    heading = _frame_values(video, "heading_angle").astype(np.float64)
    known = _frame_values(video, "vehicle_known").astype(np.int64)
    lag = ego_motion_lookback(video.fps)
    acceleration = _trailing_change(speed, known, lag, video.fps)
    heading_rate = _trailing_change(heading, known, lag, video.fps, wrap=360.0)
    action = np.where(speed < thresholds["slow_kmh"], words.index("moving_slow"), words.index("moving_fast"))
    action = np.where(acceleration > thresholds["change_kmh_per_s"], words.index("accelerating"), action)
    action = np.where(acceleration < -thresholds["change_kmh_per_s"], words.index("decelerating"), action)
    action = np.where(speed < thresholds["stopped_kmh"], words.index("stopped"), action)
    clip = EGO_CONTEXT_CLIP
    return {
        "obd_acceleration": np.clip(acceleration, -clip * OBD_ACCELERATION_SCALE, clip * OBD_ACCELERATION_SCALE),
        "heading_rate": np.clip(heading_rate, -clip * HEADING_RATE_SCALE, clip * HEADING_RATE_SCALE),
        "vehicle_action": np.where(known > 0, action, -1),
    }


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


def canvas_x_offset(track: Track, video: Video) -> float:
    """Pixels added to a track's x to put it on the joint canvas: its `x_offset` attribute
    (STIP side cameras: minus or plus one image width), 0 when it has none."""
    offset = track.attributes.get("x_offset", 0) if track.attributes else 0
    if isinstance(offset, bool) or not isinstance(offset, numbers.Real) or not math.isfinite(offset):
        record = f"{video.video_id} track {track.track_id}"
        raise InputError(f"x_offset {offset!r} is not a finite number of pixels", record=record)
    return float(offset)


def canvas_boxes(boxes: np.ndarray, x_offset: float) -> np.ndarray:
    """Boxes `(L, 4)` of one camera as float64 pixels on the joint canvas: x shifted by `x_offset`."""
    return np.asarray(boxes, dtype=np.float64).reshape(-1, 4) + np.array([x_offset, 0.0, x_offset, 0.0])


def build_node_table(video: Video) -> NodeTable:
    """All person boxes (class 0, whatever their kind) and non-person object boxes of a video,
    on the joint canvas (side-camera boxes shifted by their track's `x_offset`)."""
    sources = [(track, 0) for track in video.tracks] + [(obj, _object_class(obj, video)) for obj in video.objects]
    if not sources:
        empty = np.zeros(0, dtype=np.int64)
        return NodeTable(empty, np.zeros((0, 4)), np.zeros((0, 3)), empty, np.zeros(0, dtype=np.int16))
    frames = np.concatenate([np.asarray(t.frames, dtype=np.int64) for t, _ in sources])
    boxes = np.concatenate([canvas_boxes(t.boxes, canvas_x_offset(t, video)) for t, _ in sources])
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


def object_nodes(table: NodeTable, track_index: int, frames: np.ndarray, on_canvas: np.ndarray,
                 ped_motion: np.ndarray, width: int, height: int, max_objects: int) -> dict[str, np.ndarray]:
    """Object node arrays of the boxes `(L, 4)` (joint canvas, float64) at `frames` (L,) of one person
    (`track_index` in `table`, so its own boxes are left out) whose own box motion is `ped_motion`
    (L, 3): `object_offsets` (L+1,), `object_features` (M, Do), `object_spatial` (M, 8), `object_class` (M,)."""
    box_index, row = select_objects(table, track_index, frames, on_canvas, max_objects)  # (M,), (M,)
    ped_boxes = on_canvas[box_index]  # (M, 4)
    obj_boxes = table.boxes[row]  # (M, 4)
    scale = np.array([width, height, width, height], dtype=np.float64)
    motion = table.motion[row]
    object_features = np.concatenate(
        [obj_boxes / scale, motion, motion - ped_motion[box_index], union_mask(ped_boxes, obj_boxes)], axis=1
    ).astype(np.float32)  # (M, Do)
    offsets = np.zeros(len(frames) + 1, dtype=np.int64)
    np.cumsum(np.bincount(box_index, minlength=len(frames)), out=offsets[1:])
    return {
        "object_offsets": offsets,
        "object_features": object_features.reshape(-1, len(OBJECT_FIELDS)),
        "object_spatial": spatial_vector(ped_boxes, obj_boxes, width, height).reshape(-1, 8),
        "object_class": table.object_class[row].astype(np.int16),
    }


def extract_track(video: Video, track_index: int, table: NodeTable, max_objects: int) -> dict[str, Any]:
    """Arrays of one person track as docs/cache.md lays them out (labels included as targets).

    `boxes` and the pedestrian node are in the track's own camera image; object selection,
    object features and spatial vectors use the joint canvas (`table`, `canvas_boxes`).
    """
    track = video.tracks[track_index]
    frames = np.asarray(track.frames, dtype=np.int32)  # (L,)
    boxes = np.asarray(track.boxes, dtype=np.float32).reshape(-1, 4)  # (L, 4)
    pedestrian = pedestrian_features(frames, boxes, track.occlusion, video.width, video.height, video.fps)
    on_canvas = canvas_boxes(boxes, canvas_x_offset(track, video))  # (L, 4) float64
    ped_motion = box_motion(frames, boxes, LONG_LAG_FRAMES, video.fps, video.width, video.height)  # (L, 3)
    return {
        "frames": frames,
        "boxes": boxes,
        "pedestrian": pedestrian,
        **object_nodes(table, track_index, frames, on_canvas, ped_motion, video.width, video.height, max_objects),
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
    if spec.derive is not None:
        video = dataclasses.replace(video, context={**video.context, **spec.derive(video)})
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
