"""Common records every dataset reader produces: videos, tracks, per-frame labels and context."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

TRACK_KINDS = ("beh", "ped", "people")
"""Person tracks. beh: behaviour-annotated pedestrian; ped: bystander; people: a group box."""

OBJECT_KINDS = ("vehicle", "traffic_light", "sign", "crosswalk", "transit_station")
"""Annotated non-person objects (PIE, synthetic scenes); their kind is their class."""

BEHAVIOUR_NAMES = ("cross", "action", "look", "nod", "hand_gesture", "reaction")
"""Per-frame behaviour labels of behaviour tracks (targets only, never model inputs)."""


@dataclass
class Track:
    """One annotated object track inside a video; arrays are aligned on `frames`."""

    track_id: str
    kind: str  # one of TRACK_KINDS
    frames: np.ndarray  # (L,) int32, strictly increasing video frame indices
    boxes: np.ndarray  # (L, 4) float32 pixels x1, y1, x2, y2, clipped to the image
    occlusion: np.ndarray  # (L,) int8: 0 none, 1 part, 2 full
    old_id: str = ""
    behaviour: dict[str, np.ndarray] = field(default_factory=dict)  # name -> (L,) int8
    attributes: dict[str, int | float | str] = field(default_factory=dict)  # per-track, encoded
    appearance: dict[str, np.ndarray] = field(default_factory=dict)  # flag -> (L,) int8: 1, 0, -1 unknown

    @property
    def n_frames(self) -> int:
        return int(len(self.frames))


@dataclass
class Video:
    """One video: its size, its tracks, and per-frame scene context (traffic, ego vehicle)."""

    video_id: str
    n_frames: int
    width: int
    height: int
    fps: float
    tracks: list[Track]  # person tracks, kind in TRACK_KINDS
    context: dict[str, np.ndarray] = field(default_factory=dict)  # name -> (n_frames,) numbers
    objects: list[Track] = field(default_factory=list)  # non-person objects, kind in OBJECT_KINDS
    scene: dict[str, int] = field(default_factory=dict)  # video-level context, encoded
    clipped_boxes: int = 0  # boxes that extended past the image and were clipped
