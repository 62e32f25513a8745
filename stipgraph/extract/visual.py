"""A `Video` record, its video file(s), a segmenter and two frozen encoders -> visual-mode cache arrays.

Per person track and box: the pedestrian node is the appearance encoder's feature of the
ground-truth crop (optionally followed by geometry mode's box descriptors); each object node
is the mask encoder's feature of the object's binary mask cropped to its union box with the
pedestrian, with the 8-d spatial vector of that union box; per frame, the context node is the
mask encoder's feature of the union of all object masks. Frames are decoded in one sequential
pass, only those a track needs; crops wait in fixed-size batches, so memory holds one batch and
one frame per view (plus the output arrays). Context rows of frames no track needs stay zero.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from stipgraph.cache.spatial import spatial_vector
from stipgraph.cache.writer import FeatureMode
from stipgraph.datasets.records import Track, Video
from stipgraph.datasets.registry import get_reader
from stipgraph.errors import InputError
from stipgraph.extract.config import (
    RANDOM_ENCODER_SEEDS,
    FeaturesConfig,
    check_visual_options,
    front_camera,
    stip_cameras,
)
from stipgraph.extract.encoders import ROLES, Encoder, load_encoder
from stipgraph.extract.masks import (
    DEFAULT_PEDESTRIAN_MARGIN,
    context_mask_image,
    pedestrian_crop,
    union_mask_image,
)
from stipgraph.extract.segmenters import (
    CLASSES,
    PERSON,
    SceneObject,
    Segmenter,
    load_segmenter,
    track_x_offset,
)
from stipgraph.extract.video import iter_frames

VIEW_OFFSETS = {"front": 0, "left": -1, "right": 1}
"""Shift of each STIP camera view on the joint canvas, in image widths."""

DEFAULT_BATCH_SIZE = 32
TRIM_EVERY_FRAMES = 32
"""Decoded frames between two returns of freed heap memory to the system (glibc's malloc_trim); 0: never."""


def _malloc_trim() -> Callable[[], None]:
    """A call that hands freed heap pages back to the system where the C library can (glibc), else a no-op.

    Full-HD frames are freed and reallocated every frame; glibc then serves them from a heap
    whose freed pages it keeps, and a long video's resident set creeps up. Trimming every
    TRIM_EVERY_FRAMES frames keeps it level at the cost of a heap walk.
    """
    try:
        trim = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").malloc_trim
    except (OSError, AttributeError):
        return lambda: None
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int

    def release() -> None:
        trim(0)

    return release


RELEASE_FREE_MEMORY = _malloc_trim()
DEFAULT_SELF_IOU = 0.5  # a detected person this close to the target pedestrian is the target itself


def appearance_fields(dim: int, box_descriptors: bool = False) -> tuple[str, ...]:
    """Pedestrian node columns: `appearance_0..dim-1`, then geometry's box descriptors if asked."""
    fields = tuple(f"appearance_{i}" for i in range(dim))
    if box_descriptors:
        from stipgraph.extract.geometry import PEDESTRIAN_FIELDS

        fields += tuple(f"geometry_{name}" for name in PEDESTRIAN_FIELDS)
    return fields


def mask_fields(dim: int) -> tuple[str, ...]:
    """Object node columns: the union-box mask feature."""
    return tuple(f"union_mask_{i}" for i in range(dim))


def context_fields(dim: int) -> tuple[str, ...]:
    """Context node columns: the feature of the union of all object masks of the frame."""
    return tuple(f"context_mask_{i}" for i in range(dim))


def shift_side_view_boxes(boxes: np.ndarray, view: str, width: float) -> np.ndarray:
    """Boxes `(N, 4)` of one camera moved onto the front view's canvas: x shifted by one image
    width to the left (`left`) or right (`right`); `front` is unchanged."""
    if view not in VIEW_OFFSETS:
        raise ValueError(f"unknown view {view!r}; expected one of {list(VIEW_OFFSETS)}")
    shifted = np.array(boxes, dtype=np.float32).reshape(-1, 4)  # (N, 4) a copy
    shifted[:, [0, 2]] += VIEW_OFFSETS[view] * float(width)
    return shifted


def shift_side_view_objects(objects: Sequence[SceneObject], view: str, width: int) -> list[SceneObject]:
    """Objects of one camera moved onto the front view's canvas (boxes and masks); track ids
    get the view as prefix so a side-view box never passes for the target's own."""
    if view == "front":
        return list(objects)
    dx = VIEW_OFFSETS[view] * int(width)
    boxes = shift_side_view_boxes(np.array([o.box for o in objects]).reshape(-1, 4), view, width)
    return [
        SceneObject(
            o.class_id, box, o.mask, (o.origin[0] + dx, o.origin[1]),
            None if o.track_id is None else f"{view}:{o.track_id}", o.score,
        )
        for o, box in zip(objects, boxes)
    ]


@dataclass(frozen=True)
class SideView:
    """One extra STIP camera: its frames give the crops of the tracks annotated on it (their
    `camera` attribute) and, with a segmenter, objects that join every graph shifted by one
    image width. A `gt` front segmenter already covers side tracks (the reader merges them)."""

    view: str  # "left" or "right"
    video_path: Path
    segmenter: Segmenter | None = None


def stip_side_views(
    root: Path, video: Video, camera_views: Mapping[str, str] | None = None, segmenter: Segmenter | None = None
) -> list[SideView]:
    """The side cameras of a STIP sequence that visual extraction needs: those with tracks in
    `video` and, when `segmenter` is given (objects from the side frames), every side camera
    whose video file exists. `camera_views` maps camera suffixes to views (default: the manifest's)."""
    from stipgraph.datasets import stip
    from stipgraph.datasets.manifest import load_manifest

    cameras = dict(load_manifest("stip")["cameras"] if camera_views is None else camera_views)
    used = {t.attributes.get("camera") for t in video.tracks if t.attributes}
    sides = []
    for camera, view in sorted(cameras.items(), key=lambda item: item[1]):
        path = stip.video_path(root, video.video_id, camera)
        if view != "front" and (view in used or (segmenter is not None and path.exists())):
            sides.append(SideView(view, path, segmenter))
    return sides


class _BatchQueue:
    """Images waiting for one encoder; a full batch is encoded and its rows written to their targets."""

    def __init__(self, encoder: Encoder, batch_size: int):
        size = encoder.input_size
        self.encoder = encoder
        self.images = np.zeros((batch_size, size, size, 3), dtype=np.uint8)  # (B, S, S, 3)
        self.targets: list[tuple[Any, int]] = []
        self.seconds = 0.0
        self.encoded = 0

    def add(self, image: np.ndarray, target: Any, row: int) -> None:
        self.images[len(self.targets)] = image
        self.targets.append((target, row))
        if len(self.targets) == len(self.images):
            self.flush()

    def flush(self) -> None:
        if not self.targets:
            return
        start = time.perf_counter()
        features = self.encoder.encode(self.images[: len(self.targets)])  # (n, 512)
        self.seconds += time.perf_counter() - start
        self.encoded += len(self.targets)
        for (target, row), feature in zip(self.targets, features):
            target[row] = feature
        self.targets.clear()


def _area(boxes: np.ndarray) -> np.ndarray:
    return np.prod(np.clip(boxes[..., 2:] - boxes[..., :2], 0, None), axis=-1)


def _iou(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """IoU of one box `(4,)` with each of `boxes` `(N, 4)`."""
    low = np.maximum(box[:2], boxes[:, :2])
    high = np.minimum(box[2:], boxes[:, 2:])
    inter = np.prod(np.clip(high - low, 0, None), axis=1)  # (N,)
    union = _area(box) + _area(boxes) - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


def select_objects(
    ped_box: np.ndarray, track_id: str, objects: Sequence[SceneObject], max_objects: int, self_iou: float = DEFAULT_SELF_IOU
) -> list[int]:
    """Indices of the objects of one pedestrian box: the `max_objects` nearest by centre distance
    (ties in segmenter order), without the pedestrian itself (its own track, or an untracked
    person detection overlapping it with IoU >= `self_iou`). Matches geometry mode's choice."""
    if not objects or max_objects == 0:
        return []
    ped = np.asarray(ped_box, dtype=np.float64)  # (4,)
    boxes = np.array([o.box for o in objects], dtype=np.float64)  # (N, 4)
    is_self = np.array([o.track_id == track_id for o in objects])
    detected_person = np.array([o.track_id is None and o.class_id == PERSON for o in objects])
    is_self |= detected_person & (_iou(ped, boxes) >= self_iou)
    centres = ((boxes[:, :2] + boxes[:, 2:]) - (ped[:2] + ped[2:])) / 2  # (N, 2)
    distance = np.hypot(centres[:, 0], centres[:, 1])
    candidates = np.flatnonzero(~is_self)
    order = candidates[np.argsort(distance[candidates], kind="stable")]
    return order[:max_objects].tolist()


def _track_view(video: Video, track: Track, views: Sequence[str]) -> str:
    view = str(track.attributes.get("camera", "front")) if track.attributes else "front"
    if view not in views:
        raise InputError(
            f"track is annotated on the {view} camera, but no {view} video was given",
            record=f"{video.video_id} track {track.track_id}",
        )
    return view


def boxes_by_frame(video: Video) -> dict[int, list[tuple[int, int]]]:
    """Frame -> `(track index, row)` of every person box in it; frames must lie inside the video."""
    by_frame: dict[int, list[tuple[int, int]]] = {}
    for index, track in enumerate(video.tracks):
        frames = np.asarray(track.frames).tolist()
        if frames and (frames[0] < 0 or frames[-1] >= video.n_frames):
            raise InputError(
                f"track frames {frames[0]}..{frames[-1]} lie outside the video's {video.n_frames} frames",
                record=f"{video.video_id} track {track.track_id}",
            )
        for row, frame in enumerate(frames):
            by_frame.setdefault(int(frame), []).append((index, row))
    return by_frame


def extract_video_visual(
    video: Video,
    video_path: Path,
    segmenter: Segmenter,
    appearance_encoder: Encoder,
    mask_encoder: Encoder,
    max_objects: int = 10,
    batch_size: int = DEFAULT_BATCH_SIZE,
    pedestrian_margin: float = DEFAULT_PEDESTRIAN_MARGIN,
    box_descriptors: bool = False,
    side_views: Sequence[SideView] = (),
    self_iou: float = DEFAULT_SELF_IOU,
    timings: dict[str, float] | None = None,
) -> dict[str, Any]:
    """Visual features of one video: `{"context": (n_frames, Dc), "tracks": {id: arrays}}`, the
    layout `cache_writer.write_video_part` takes (arrays of `TRACK_ARRAYS` plus `labels`).

    `timings`, if given, receives seconds spent decoding, segmenting, cropping and encoding,
    and the counts of frames and images.
    """
    if max_objects < 0 or batch_size < 1:
        raise ValueError(f"max_objects must be >= 0 and batch_size >= 1, got {max_objects}, {batch_size}")
    crops = _Crops(_BatchQueue(appearance_encoder, batch_size), _BatchQueue(mask_encoder, batch_size),
                   max_objects, pedestrian_margin, self_iou)
    rows = _VisualRows.empty(video, appearance_encoder.feature_dim, mask_encoder.feature_dim)
    by_frame = boxes_by_frame(video)
    canvas = _joint_canvas(video, video_path, segmenter, side_views)
    clock = _queue_frames(video, by_frame, canvas, rows, crops)
    crops.appearance.flush()
    crops.masks.flush()

    tracks = {
        track.track_id: _track_arrays(video, index, rows, box_descriptors, mask_encoder.feature_dim)
        for index, track in enumerate(video.tracks)
    }
    if timings is not None:
        appearance, masks = crops.appearance, crops.masks
        timings.update(
            decode_s=clock["decode"], segment_s=clock["segment"], crop_s=clock["crop"],
            encode_appearance_s=appearance.seconds, encode_mask_s=masks.seconds,
            frames=float(len(by_frame)), appearance_images=float(appearance.encoded), mask_images=float(masks.encoded),
        )
    return {"context": rows.context, "tracks": tracks}


@dataclass(frozen=True)
class _Canvas:
    """The camera views of one extraction and where their boxes land on the front view's canvas."""

    views: list[tuple[str, Path, Segmenter | None]]  # (view, video file, segmenter or None), front first
    names: list[str]  # the views' names, in `views` order
    track_views: list[str]  # per track: the view its boxes are annotated on
    shifts: np.ndarray  # (n_tracks, 4) x offset of each track's boxes onto the canvas
    box: np.ndarray  # (4,) the joint canvas, x1 y1 x2 y2


def _joint_canvas(video: Video, video_path: Path, segmenter: Segmenter, side_views: Sequence[SideView]) -> _Canvas:
    """The front view plus `side_views`, checked distinct and known, each track's view and the joint canvas."""
    views = [("front", video_path, segmenter)] + [(side.view, side.video_path, side.segmenter) for side in side_views]
    names = [view for view, _, _ in views]
    if len(set(names)) != len(names) or not set(names) <= set(VIEW_OFFSETS):
        raise ValueError(f"views must be distinct and among {list(VIEW_OFFSETS)}, got {names}")
    track_views = [_track_view(video, track, names) for track in video.tracks]
    shifts = np.array([[track_x_offset(t), 0, track_x_offset(t), 0] for t in video.tracks], np.float32).reshape(-1, 4)
    offsets = [VIEW_OFFSETS[view] for view in names]
    box = np.array([min(offsets) * video.width, 0, (max(offsets) + 1) * video.width, video.height], dtype=np.float32)
    return _Canvas(views, names, track_views, shifts, box)


@dataclass
class _VisualRows:
    """The output arrays of one video, which the encoder queues fill as their batches are encoded."""

    context: np.ndarray  # (n_frames, Dc)
    pedestrian: list[np.ndarray]  # (L, 512) each
    object_features: list[list[np.ndarray | None]]  # M rows each, filled by the queue
    object_spatial: list[list[np.ndarray]]  # (n, 8) blocks each
    object_class: list[list[int]]
    object_counts: list[np.ndarray]  # (L,) objects per box

    @classmethod
    def empty(cls, video: Video, appearance_dim: int, context_dim: int) -> _VisualRows:
        """Zero context and pedestrian rows for every frame and box of `video`, no object rows yet."""
        return cls(
            context=np.zeros((video.n_frames, context_dim), dtype=np.float32),
            pedestrian=[np.zeros((t.n_frames, appearance_dim), np.float32) for t in video.tracks],
            object_features=[[] for _ in video.tracks],
            object_spatial=[[] for _ in video.tracks],
            object_class=[[] for _ in video.tracks],
            object_counts=[np.zeros(t.n_frames, np.int64) for t in video.tracks],
        )


@dataclass(frozen=True)
class _Crops:
    """How one extraction crops and queues its images: the two encoder queues and the crop options."""

    appearance: _BatchQueue
    masks: _BatchQueue  # object union masks and frame context share the mask encoder
    max_objects: int
    pedestrian_margin: float
    self_iou: float


def _frame_objects(video: Video, canvas: _Canvas, frame_index: int, rgb_of: Mapping[str, np.ndarray]) -> list[SceneObject]:
    """The objects every view's segmenter finds in one frame, moved onto the joint canvas."""
    objects: list[SceneObject] = []
    for view, _, view_segmenter in canvas.views:
        if view_segmenter is not None:
            objects += shift_side_view_objects(view_segmenter.segment(video, frame_index, rgb_of[view]), view, video.width)
    return objects


def _queue_box(
    video: Video, index: int, row: int, rgb: np.ndarray, objects: Sequence[SceneObject],
    canvas: _Canvas, rows: _VisualRows, crops: _Crops,
) -> None:
    """Queue one person box: its pedestrian crop, then the union mask of each object chosen for it."""
    track = video.tracks[index]
    view_box = np.asarray(track.boxes[row], dtype=np.float32)  # in its own camera's image
    crop = pedestrian_crop(rgb, view_box, crops.appearance.encoder.input_size, crops.pedestrian_margin)
    crops.appearance.add(crop, rows.pedestrian[index], row)
    ped_box = view_box + canvas.shifts[index]  # on the joint canvas
    chosen = select_objects(ped_box, track.track_id, objects, crops.max_objects, crops.self_iou)
    rows.object_counts[index][row] = len(chosen)
    if chosen:
        obj_boxes = np.array([objects[i].box for i in chosen], dtype=np.float32)  # (n, 4)
        rows.object_spatial[index].append(spatial_vector(ped_box, obj_boxes, video.width, video.height))  # (n, 8)
    mask_size = crops.masks.encoder.input_size
    for i in chosen:
        obj = objects[i]
        features = rows.object_features[index]
        features.append(None)
        crops.masks.add(union_mask_image(ped_box, obj.box, obj.mask, obj.origin, mask_size), features, len(features) - 1)
        rows.object_class[index].append(obj.class_id)


def _queue_frames(
    video: Video, by_frame: Mapping[int, list[tuple[int, int]]], canvas: _Canvas, rows: _VisualRows, crops: _Crops
) -> dict[str, float]:
    """Decode the wanted frames of every view in one pass and queue each frame's context mask and
    boxes; seconds spent decoding, segmenting and cropping (batches encoded on the way excluded)."""
    streams = [iter_frames(path, sorted(by_frame), expected_size=(video.width, video.height)) for _, path, _ in canvas.views]
    mask_size = crops.masks.encoder.input_size
    clock = {"decode": 0.0, "segment": 0.0, "crop": 0.0}
    start = time.perf_counter()
    for count, decoded in enumerate(zip(*streams), 1):
        clock["decode"] += time.perf_counter() - start
        if TRIM_EVERY_FRAMES and count % TRIM_EVERY_FRAMES == 0:
            RELEASE_FREE_MEMORY()
        frame_index = decoded[0][0]
        rgb_of = {view: rgb for view, (_, rgb) in zip(canvas.names, decoded)}
        start = time.perf_counter()
        objects = _frame_objects(video, canvas, frame_index, rgb_of)
        clock["segment"] += time.perf_counter() - start

        start = time.perf_counter()
        context = context_mask_image([(o.mask, o.origin) for o in objects], canvas.box, mask_size)
        crops.masks.add(context, rows.context, frame_index)
        for index, row in by_frame[frame_index]:
            _queue_box(video, index, row, rgb_of[canvas.track_views[index]], objects, canvas, rows, crops)
        clock["crop"] += time.perf_counter() - start
        start = time.perf_counter()
    clock["crop"] -= crops.appearance.seconds + crops.masks.seconds  # full batches were encoded inside the loop
    return clock


def _track_arrays(video: Video, index: int, rows: _VisualRows, box_descriptors: bool, object_dim: int) -> dict[str, Any]:
    """The cache arrays of one track from its filled rows (plus geometry's box descriptors if asked)."""
    track = video.tracks[index]
    ped_features = rows.pedestrian[index]
    if box_descriptors:
        from stipgraph.extract.geometry import pedestrian_features

        geometry = pedestrian_features(track.frames, track.boxes, track.occlusion, video.width, video.height, video.fps)
        ped_features = np.concatenate([ped_features, geometry], axis=1)  # (L, 512 + Dg)
    features, spatial = rows.object_features[index], rows.object_spatial[index]
    return {
        "frames": np.asarray(track.frames, dtype=np.int32),
        "boxes": np.asarray(track.boxes, dtype=np.float32).reshape(-1, 4),
        "pedestrian": ped_features.astype(np.float32),
        "object_offsets": np.concatenate([[0], np.cumsum(rows.object_counts[index])]).astype(np.int64),  # (L+1,)
        "object_features": np.stack(features) if features else np.zeros((0, object_dim), np.float32),
        "object_spatial": np.concatenate(spatial) if spatial else np.zeros((0, 8), np.float32),
        "object_class": np.asarray(rows.object_class[index], dtype=np.int16),
        "labels": {name: np.asarray(values, dtype=np.int8) for name, values in track.behaviour.items()},
    }


def visual_feature_mode(
    video_path: Callable[[Video], Path],
    segmenter: Segmenter,
    appearance_encoder: Encoder,
    mask_encoder: Encoder,
    max_objects: int = 10,
    batch_size: int = DEFAULT_BATCH_SIZE,
    pedestrian_margin: float = DEFAULT_PEDESTRIAN_MARGIN,
    box_descriptors: bool = False,
    side_views: Callable[[Video], Sequence[SideView]] | None = None,
) -> FeatureMode:
    """What visual mode contributes to a cache: identities, column names and the extractor."""
    identity: Mapping[str, str] = {
        "appearance": appearance_encoder.identity,
        "mask": mask_encoder.identity,
        "segmenter": segmenter.identity,
    }
    return FeatureMode(
        name="visual",
        encoder="visual-v1 " + " ".join(f"{k}={v}" for k, v in identity.items()),
        weights=f"appearance={appearance_encoder.weights}; mask={mask_encoder.weights}",
        preprocessing={
            "appearance": appearance_encoder.preprocessing,
            "mask": mask_encoder.preprocessing,
            "pedestrian_margin": float(pedestrian_margin),
            "mask_resize": "cv2.INTER_AREA of the 0/255 union-box mask",
            "box_descriptors": bool(box_descriptors),
        },
        pedestrian_fields=appearance_fields(appearance_encoder.feature_dim, box_descriptors),
        object_fields=mask_fields(mask_encoder.feature_dim),
        context_fields=context_fields(mask_encoder.feature_dim),
        object_classes=CLASSES,
        extract_video=lambda video: extract_video_visual(
            video,
            video_path(video),
            segmenter,
            appearance_encoder,
            mask_encoder,
            max_objects,
            batch_size,
            pedestrian_margin,
            box_descriptors,
            side_views(video) if side_views is not None else (),
        ),
    )


def feature_mode(cfg: FeaturesConfig) -> FeatureMode:
    """Mode 'visual': the two encoders and the segmenter, loaded once (missing or foreign weights
    are an InputError naming the file, raised before anything is written)."""
    check_visual_options(cfg)
    if cfg.encoder == "imagenet":  # one set of weights serves both roles
        shared = load_encoder("imagenet", cfg.weights, input_size=cfg.input_size, offline=cfg.offline)
        encoders = {role: shared for role in ROLES}
    else:
        encoders = {
            role: load_encoder(cfg.encoder, role=role, seed=RANDOM_ENCODER_SEEDS[role], input_size=cfg.input_size)
            for role in ROLES
        }
    segmenter = load_segmenter(cfg.segmenter, weights_file=cfg.segmenter_weights, stip_root=cfg.root,
                               **({"offline": cfg.offline} if cfg.segmenter == "maskrcnn" else {}))
    side_views = None
    if cfg.dataset == "stip" and cfg.three_camera:
        side_segmenter = segmenter if cfg.segmenter == "maskrcnn" else None  # gt covers side tracks; stip: front only
        side_views = functools.partial(stip_side_views, Path(cfg.root), camera_views=stip_cameras(cfg),
                                       segmenter=side_segmenter)
    reader, root, camera = get_reader(cfg.dataset), Path(cfg.root), front_camera(cfg)
    return visual_feature_mode(
        lambda video: reader.video_path(root, video.video_id, camera),
        segmenter,
        encoders["appearance"],
        encoders["mask"],
        max_objects=cfg.max_objects,
        batch_size=cfg.batch_size,
        pedestrian_margin=float(cfg.pedestrian_margin),
        box_descriptors=bool(cfg.box_descriptors),
        side_views=side_views,
    )
