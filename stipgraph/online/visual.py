"""A frame's RGB image, boxes and objects -> its visual-mode feature rows, through stage one's crops and encoders.

The objects of a frame are what the `gt` segmenter gives offline: every tracked pedestrian as a
person (its filled box) and then the given objects, with their masks where given. Per pedestrian:
the appearance encoder's feature of its crop (then, with box descriptors, geometry mode's
pedestrian row), and per chosen object the mask encoder's feature of its mask in the union box
with the pedestrian; per frame, the mask encoder's feature of the union of all masks. All crops
of a frame go through the encoders in one batch per encoder.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from stipgraph.cache.spatial import spatial_vector
from stipgraph.errors import InputError
from stipgraph.extract.encoders import Encoder
from stipgraph.extract.geometry import PEDESTRIAN_FIELDS, pedestrian_features
from stipgraph.extract.masks import box_mask, context_mask_image, pedestrian_crop, tight_mask, union_mask_image
from stipgraph.extract.segmenters import CLASSES, PERSON, SceneObject
from stipgraph.extract.visual import DEFAULT_SELF_IOU, select_objects
from stipgraph.online.geometry import BoxHistory
from stipgraph.online.inputs import (
    CheckedFrame,
    FrameFeatures,
    FrameObject,
    Pedestrian,
    check_objects,
    check_pedestrians,
)


class VisualFeatures:
    """Visual-mode feature rows frame by frame for one video (`reset` for the next): two frozen encoders,
    the extraction's crop margin, object count and box descriptors switch."""

    mode = "visual"

    def __init__(self, appearance: Encoder, mask: Encoder, width: int, height: int, fps: float, max_objects: int,
                 pedestrian_margin: float, box_descriptors: bool = False, self_iou: float = DEFAULT_SELF_IOU):
        self.appearance, self.mask = appearance, mask
        self.width, self.height, self.fps = int(width), int(height), float(fps)
        self.max_objects = int(max_objects)
        self.margin = float(pedestrian_margin)
        self.box_descriptors = bool(box_descriptors)
        self.self_iou = float(self_iou)
        self.reset()

    def check_scene(self, scene: Mapping[str, Any] | None) -> dict[str, int]:
        """Visual features read no scene values: a mapping (or None) is all that is asked; changes nothing."""
        if scene is not None and not isinstance(scene, Mapping):
            raise InputError(f"scene is a {type(scene).__name__}, expected a mapping of names to values")
        return {}

    def reset(self, scene: Mapping[str, Any] | None = None) -> None:
        """Forget every track (visual features read no scene values)."""
        self.check_scene(scene)
        self.people: dict[str, BoxHistory] = {}

    def drop(self, track_id: str) -> None:
        self.people.pop(track_id, None)

    def _mask(self, obj: FrameObject, index: int, frame: int) -> np.ndarray | None:
        """An object's mask as a bool (H, W) array (None: none given), else an InputError."""
        if obj.mask is None:
            return None
        try:
            full = np.asarray(obj.mask)
        except (TypeError, ValueError):
            full = np.zeros(0)
        if full.shape != (self.height, self.width) or full.dtype.kind not in "biu":
            record = f"frame {frame} object {obj.track_id if obj.track_id is not None else index}"
            raise InputError(f"mask is {full.dtype} {tuple(full.shape)}, expected a bool ({self.height}, "
                             f"{self.width}) array over the image", record=record)
        return full.astype(bool)

    def _object(self, obj: FrameObject, box: np.ndarray, kind: int, full: np.ndarray | None) -> SceneObject:
        tight = None if full is None else tight_mask(full)
        if tight is None:
            mask, origin = box_mask(box)
        else:
            mask, origin, _ = tight
        return SceneObject(kind, box, mask, origin, None if obj.track_id is None else f"object:{obj.track_id}")

    def check(self, frame: int, pedestrians: Sequence[Pedestrian], objects: Sequence[FrameObject] = (),
              context: Mapping[str, Any] | None = None, image: np.ndarray | None = None) -> CheckedFrame:
        """One frame's inputs checked (`context` is not read in this mode), or an InputError; changes nothing.
        `image` (H, W, 3) uint8 RGB is required."""
        if image is None:
            raise InputError("visual mode needs the frame's image", record=f"frame {frame}")
        try:
            image = np.asarray(image)
        except (TypeError, ValueError):
            image = np.zeros(0)
        if image.shape != (self.height, self.width, 3) or image.dtype != np.uint8:
            raise InputError(f"image is {image.dtype} {tuple(image.shape)}, expected uint8 "
                             f"({self.height}, {self.width}, 3) RGB", record=f"frame {frame}")
        if context is not None and not isinstance(context, Mapping):
            raise InputError(f"context is a {type(context).__name__}, expected a mapping of names to values",
                             record=f"frame {frame}")
        people = check_pedestrians(pedestrians, frame, self.width, self.height)
        kept = check_objects(objects, frame, self.width, self.height, CLASSES)
        masks = [self._mask(obj, index, frame) for index, (obj, _, _) in enumerate(kept)]
        return CheckedFrame(frame, people, kept, {}, image, masks)

    def frame(self, checked: CheckedFrame) -> FrameFeatures:
        """The feature rows of one checked frame."""
        frame, image = checked.frame, checked.image
        pedestrians = [pedestrian for pedestrian, _ in checked.pedestrians]
        boxes = [box for _, box in checked.pedestrians]
        scene = [SceneObject(PERSON, box, *box_mask(box), track_id=p.track_id) for p, box in zip(pedestrians, boxes)]
        scene += [self._object(obj, box, kind, mask) for (obj, box, kind), mask in zip(checked.objects, checked.masks)]
        appearance_size, mask_size = self.appearance.input_size, self.mask.input_size
        canvas = np.array([0, 0, self.width, self.height], dtype=np.float32)
        mask_images = [context_mask_image([(o.mask, o.origin) for o in scene], canvas, mask_size)]
        crops, spatial, classes, counts, rows = [], [], [], [], []
        for pedestrian, box in zip(pedestrians, boxes):
            crops.append(pedestrian_crop(image, box, appearance_size, self.margin))
            chosen = select_objects(box, pedestrian.track_id, scene, self.max_objects, self.self_iou)
            counts.append(len(chosen))
            chosen_boxes = np.array([scene[i].box for i in chosen], dtype=np.float32).reshape(-1, 4)
            spatial.append(spatial_vector(box, chosen_boxes, self.width, self.height).reshape(-1, 8))
            classes.append(np.array([scene[i].class_id for i in chosen], dtype=np.int64))
            mask_images += [union_mask_image(box, scene[i].box, scene[i].mask, scene[i].origin, mask_size)
                            for i in chosen]
            history = self.people.setdefault(pedestrian.track_id, BoxHistory())
            history.add(frame, box, int(pedestrian.occlusion))
            if self.box_descriptors:
                frames, track_boxes, occlusion = history.arrays()
                rows.append(pedestrian_features(frames, track_boxes, occlusion, self.width, self.height, self.fps)[-1])
        size = self.appearance.feature_dim
        appearance = self.appearance.encode(np.stack(crops)) if crops else np.zeros((0, size), np.float32)
        encoded = self.mask.encode(np.stack(mask_images))  # (1 + sum n_i, 512)
        pedestrian = appearance if not self.box_descriptors else np.concatenate(
            [appearance, np.asarray(rows, np.float32).reshape(len(boxes), len(PEDESTRIAN_FIELDS))], axis=1)
        offsets = np.concatenate([[1], 1 + np.cumsum(counts)]).astype(np.int64)
        return FrameFeatures(
            pedestrian=pedestrian.astype(np.float32),
            context=encoded[0].astype(np.float32),
            boxes=np.asarray(boxes, np.float32).reshape(-1, 4),
            objects=[encoded[offsets[i] : offsets[i + 1]] for i in range(len(boxes))],
            spatial=spatial,
            object_class=classes,
        )
