"""A video record and one decoded frame -> its objects of interest: class id, binary mask and box.

Three sources: `gt` (annotated boxes filled as masks), `maskrcnn` (torchvision Mask R-CNN with
COCO weights, never downloaded) and `stip` (STIP's precomputed Mapillary-class instance files,
decoded by the STIP reader, which handles list and compressed RLE without pycocotools).

Boxes and masks are in the coordinates of the joint canvas on which views are merged: `gt`
shifts each track by its `x_offset` attribute (STIP side cameras, one image width), the other
segmenters see one view's frame and return that view's coordinates (see `visual.py` for the shift).

Class ids are positions in `CLASSES`. The first six are geometry mode's `OBJECT_CLASSES`
(`("person",) + records.OBJECT_KINDS`), so the two modes share ids; `road_user` (riders) comes
after them. `CLASS_GROUP` gives each id the paper's category (Table I: vehicle, road user,
environment) or `person` for other pedestrians, which the paper leaves out and geometry mode
keeps.

COCO (Mask R-CNN) -> class: person -> person; bicycle, car, motorcycle, bus, train, truck ->
vehicle; traffic light -> traffic_light; stop sign -> sign. COCO cannot tell a rider from a
pedestrian, so riders come out as person, and nothing maps to road_user or crosswalk.

Mapillary Vistas instance classes (STIP) -> class: 4 person -> person; 5 bicyclist,
6 motorcyclist, 7 other rider -> road_user; 28 bicycle, 29 boat, 30 bus, 31 car, 32 caravan,
33 motorcycle, 34 other vehicle, 35 trailer, 36 truck, 37 wheeled slow -> vehicle;
3 crosswalk (plain), 8 crosswalk (zebra marking) -> crosswalk; 24 traffic light -> traffic_light.
(The STIP authors' own code put riders with vehicles; the paper's table lists them as road users.)
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from stipgraph.datasets import stip_masks
from stipgraph.datasets.records import OBJECT_KINDS, Track, Video
from stipgraph.errors import InputError
from stipgraph.extract.config import SEGMENTERS
from stipgraph.extract.encoders import file_sha256
from stipgraph.extract.masks import box_mask, paste_mask, tight_mask
from stipgraph.extract.weights import hub_path
from stipgraph.extract.weights import weights_file as weights_file_for

CLASSES = ("person",) + OBJECT_KINDS + ("road_user",)
"""Object class names; the id of a class is its position (0 person, 1 vehicle, 2 traffic_light,
3 sign, 4 crosswalk, 5 transit_station, 6 road_user)."""

PERSON, VEHICLE, TRAFFIC_LIGHT, SIGN, CROSSWALK = (CLASSES.index(n) for n in ("person",) + OBJECT_KINDS[:4])
ROAD_USER = CLASSES.index("road_user")

CLASS_GROUP = {
    "person": "person",
    "vehicle": "vehicle",
    "road_user": "road_user",
    "traffic_light": "environment",
    "sign": "environment",
    "crosswalk": "environment",
    "transit_station": "environment",
}
"""The paper's object category of each class (`person`: other pedestrians, not in the paper)."""

COCO_TO_CLASS = {1: PERSON, 2: VEHICLE, 3: VEHICLE, 4: VEHICLE, 6: VEHICLE, 7: VEHICLE, 8: VEHICLE, 10: TRAFFIC_LIGHT, 13: SIGN}
"""torchvision COCO category id (91-way, 0 background) -> class id; other categories are dropped."""

MAPILLARY_TO_CLASS = {
    4: PERSON,
    5: ROAD_USER, 6: ROAD_USER, 7: ROAD_USER,
    **{index: VEHICLE for index in range(28, 38)},
    3: CROSSWALK, 8: CROSSWALK,
    24: TRAFFIC_LIGHT,
}
"""Mapillary Vistas instance class id (STIP `_segm.npy` index, 0 background) -> class id."""

MASKRCNN_FILE = "maskrcnn_resnet50_fpn_coco-bf2d0c1e.pth"
"""File name torchvision gives the COCO Mask R-CNN weights in the torch hub cache."""


@dataclass
class SceneObject:
    """One object of interest in one frame of one view."""

    class_id: int  # index into CLASSES
    box: np.ndarray  # (4,) float32 x1, y1, x2, y2 pixels
    mask: np.ndarray  # (h, w) bool, the mask over its own pixel box
    origin: tuple[int, int]  # (x, y) of mask[0, 0]
    track_id: str | None = None  # gt: the annotated track of the box, so a track can skip itself
    score: float = 1.0

    def full_mask(self, width: int, height: int) -> np.ndarray:
        """The mask on a `(height, width)` image (parts outside it are cut)."""
        return paste_mask(np.zeros((height, width), dtype=bool), (0, 0), self.mask, self.origin)


class Segmenter(Protocol):
    """Anything that turns a frame into objects of interest."""

    identity: str

    def segment(self, video: Video, frame_index: int, rgb: np.ndarray | None) -> list[SceneObject]:
        """Objects of one frame (`rgb` uint8 `(H, W, 3)`; `gt` needs no pixels)."""
        ...


def _keep(classes: Collection[int] | None) -> frozenset[int]:
    keep = frozenset(range(len(CLASSES)) if classes is None else (int(c) for c in classes))
    unknown = sorted(c for c in keep if not 0 <= c < len(CLASSES))
    if unknown:
        raise InputError(f"unknown object class ids {unknown}; classes are {dict(enumerate(CLASSES))}")
    return keep


def _classes_suffix(classes: frozenset[int]) -> str:
    return "" if classes == _keep(None) else "/classes=" + ",".join(map(str, sorted(classes)))


def track_x_offset(track: Track) -> int:
    """Pixels to add to a track's x to put it on the joint canvas (STIP side cameras; else 0)."""
    return int(track.attributes.get("x_offset", 0)) if track.attributes else 0


class GroundTruthSegmenter:
    """Annotated boxes as filled masks: every person track (class person) and every annotated
    non-person object (`Video.objects`, class by kind), in the reader's track order, shifted
    by each track's `x_offset` attribute (0 when absent) onto the joint canvas."""

    def __init__(self, classes: Collection[int] | None = None):
        self.classes = _keep(classes)
        self.identity = "gt-boxes" + _classes_suffix(self.classes)
        self._video_id: str | None = None
        self._by_frame: dict[int, list[tuple[int, np.ndarray, str]]] = {}

    def _index(self, video: Video) -> None:
        by_frame: dict[int, list[tuple[int, np.ndarray, str]]] = {}
        sources = [(track, PERSON) for track in video.tracks]
        for obj in video.objects:
            if obj.kind not in OBJECT_KINDS:
                raise InputError(f"object kind {obj.kind!r} is not one of {list(OBJECT_KINDS)}", record=f"{video.video_id} object {obj.track_id}")
            sources.append((obj, CLASSES.index(obj.kind)))
        for track, class_id in sources:
            if class_id not in self.classes:
                continue
            boxes = np.asarray(track.boxes, dtype=np.float32).reshape(-1, 4)  # (L, 4)
            boxes = boxes + np.float32(track_x_offset(track)) * np.array([1, 0, 1, 0], np.float32)
            for frame, box in zip(np.asarray(track.frames).tolist(), boxes):
                by_frame.setdefault(int(frame), []).append((class_id, box, track.track_id))
        self._video_id, self._by_frame = video.video_id, by_frame

    def segment(self, video: Video, frame_index: int, rgb: np.ndarray | None = None) -> list[SceneObject]:
        if video.video_id != self._video_id:
            self._index(video)
        objects = []
        for class_id, box, track_id in self._by_frame.get(int(frame_index), []):
            mask, origin = box_mask(box)
            objects.append(SceneObject(class_id, box.copy(), mask, origin, track_id))
        return objects


class StipInstanceSegmenter:
    """STIP's precomputed front-camera instances, read through `stipgraph.datasets.stip`
    (`<seq>/instances/<seq>_idx00.mkv/<t0>--<t1>/<F>_segm.npy`, F the 1-based frame number;
    list or compressed RLE counts). Frames without an instance file have no objects."""

    def __init__(self, root: Path, classes: Collection[int] | None = None):
        self.root = Path(root)
        self.classes = _keep(classes)
        self.identity = "stip-instances-mapillary" + _classes_suffix(self.classes)
        self._mapillary = sorted(m for m, c in MAPILLARY_TO_CLASS.items() if c in self.classes)
        self._video_id: str | None = None
        self._frames: frozenset[int] = frozenset()

    def frames_with_instances(self, video: Video) -> list[int]:
        """0-based frames of the video that have an instance file."""
        if video.video_id != self._video_id:
            self._video_id, self._frames = video.video_id, frozenset(stip_masks.instance_frames(self.root, video.video_id))
        return sorted(self._frames)

    def segment(self, video: Video, frame_index: int, rgb: np.ndarray | None = None) -> list[SceneObject]:
        if int(frame_index) not in self.frames_with_instances(video) or not self._mapillary:
            return []
        objects = []
        for mapillary_id, full in stip_masks.read_instances(self.root, video.video_id, int(frame_index), self._mapillary):
            if full.shape != (video.height, video.width):
                raise InputError(
                    f"mask of class {mapillary_id} in frame {frame_index} is {full.shape[1]}x{full.shape[0]}, "
                    f"the video is {video.width}x{video.height}",
                    self.root / video.video_id / "instances",
                )
            tight = tight_mask(full)
            if tight is not None:
                mask, origin, box = tight
                objects.append(SceneObject(MAPILLARY_TO_CLASS[mapillary_id], box, mask, origin))
        return objects


def maskrcnn_weights_path() -> Path:
    """Where the COCO Mask R-CNN weights are looked for (and downloaded to) when no file is given."""
    from torchvision.models.detection import MaskRCNN_ResNet50_FPN_Weights

    return hub_path(MaskRCNN_ResNet50_FPN_Weights.COCO_V1)


def objects_from_detections(
    labels: np.ndarray, scores: np.ndarray, masks: np.ndarray, score_threshold: float, mask_threshold: float,
    classes: Collection[int],
) -> list[SceneObject]:
    """Mask R-CNN outputs (labels (N,), scores (N,), soft masks (N, H, W)) -> objects of mapped classes."""
    objects = []
    for label, score, soft in zip(np.asarray(labels).tolist(), np.asarray(scores).tolist(), masks):
        class_id = COCO_TO_CLASS.get(int(label))
        if class_id is None or class_id not in classes or score < score_threshold:
            continue
        tight = tight_mask(np.asarray(soft) >= mask_threshold)
        if tight is not None:
            mask, origin, box = tight
            objects.append(SceneObject(class_id, box, mask, origin, score=float(score)))
    return objects


@dataclass
class MaskRCNNSegmenter:
    """A frozen torchvision Mask R-CNN (COCO) whose detections of mapped classes become objects."""

    model: torch.nn.Module
    identity: str
    score_threshold: float = 0.5
    mask_threshold: float = 0.5
    classes: frozenset[int] = field(default_factory=lambda: _keep(None))
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    def __post_init__(self) -> None:
        self.model.to(self.device)
        self.model.eval()  # frozen
        self.model.requires_grad_(False)  # frozen

    def segment(self, video: Video, frame_index: int, rgb: np.ndarray | None) -> list[SceneObject]:
        if rgb is None:
            raise ValueError("Mask R-CNN needs the frame's pixels")
        with torch.inference_mode():  # frozen: no autograd graph
            image = torch.from_numpy(np.ascontiguousarray(rgb)).to(self.device).permute(2, 0, 1).float() / 255.0  # (3, H, W)
            output = self.model([image])[0]
        return objects_from_detections(
            output["labels"].cpu().numpy(),
            output["scores"].cpu().numpy(),
            output["masks"][:, 0].cpu().numpy(),  # (N, H, W) soft masks
            self.score_threshold,
            self.mask_threshold,
            self.classes,
        )


def load_maskrcnn_segmenter(
    weights_file: str | Path | None = None,
    score_threshold: float = 0.5,
    mask_threshold: float = 0.5,
    classes: Collection[int] | None = None,
    device: str | torch.device = "cpu",
    offline: bool = False,
    **model_options: Any,
) -> MaskRCNNSegmenter:
    """Mask R-CNN (ResNet-50 FPN) with COCO weights from `weights_file` or the torch hub cache (a missing
    file is downloaded through torchvision unless `offline` or STIPGRAPH_OFFLINE is set).

    `model_options` go to `maskrcnn_resnet50_fpn` (e.g. `min_size`, `max_size`, `box_score_thresh`).
    """
    from torchvision.models.detection import (
        MaskRCNN_ResNet50_FPN_Weights,
        maskrcnn_resnet50_fpn,
    )

    path = weights_file_for(MaskRCNN_ResNet50_FPN_Weights.COCO_V1, weights_file, "COCO Mask R-CNN",
                            "--segmenter-weights", offline)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises many types for a corrupt or foreign file
        raise InputError(f"cannot read as a torch weights file ({type(error).__name__}: {error})", path) from None
    model = maskrcnn_resnet50_fpn(weights=None, weights_backbone=None, num_classes=91, **model_options)  # never downloads
    try:
        model.load_state_dict(state)
    except (RuntimeError, TypeError, AttributeError) as error:
        first = str(error).strip().splitlines()[0]
        raise InputError(f"not a COCO Mask R-CNN ResNet-50 FPN state_dict: {first}", path) from None
    keep = _keep(classes)
    options = "".join(f"/{name}={model_options[name]}" for name in sorted(model_options))
    identity = (
        f"maskrcnn_resnet50_fpn/coco_v1/{file_sha256(path)[:8]}/score{score_threshold:g}/mask{mask_threshold:g}"
        + options
        + _classes_suffix(keep)
    )
    return MaskRCNNSegmenter(model, identity, score_threshold, mask_threshold, keep, torch.device(device))




def load_segmenter(
    kind: str,
    classes: Collection[int] | None = None,
    weights_file: str | Path | None = None,
    stip_root: str | Path | None = None,
    **maskrcnn_options: Any,
) -> Segmenter:
    """A segmenter by name: `gt`, `maskrcnn` (weights from `weights_file` or the hub cache) or
    `stip` (instance files under the STIP dataset root `stip_root`)."""
    if kind == "gt":
        return GroundTruthSegmenter(classes)
    if kind == "maskrcnn":
        return load_maskrcnn_segmenter(weights_file, classes=classes, **maskrcnn_options)
    if kind == "stip":
        if stip_root is None:
            raise InputError("the stip segmenter needs the STIP dataset root (stip_root)")
        return StipInstanceSegmenter(stip_root, classes)
    raise InputError(f"unknown segmenter {kind!r}; expected one of {list(SEGMENTERS)}")
