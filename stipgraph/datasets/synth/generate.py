"""Synthetic dataset generator: a seed and a format name -> a JAAD, STIP or PIE root with videos.

Scenes come from `synth.scene.simulate_scene` (its docstring states the planted crossing rule:
only pedestrians waiting at the crosswalk cross, and they decide at the first frame where the
light is red for cars and no moving vehicle is within 8 m of the crosswalk). The writers in
`synth.writers` and `synth.stip_writer` put them on disk in the dataset's own layout, so the real
readers read them through the same code as real data. A `synthetic_report.json` beside the dataset folders records
what was generated (track counts, crossing frames) for tests to compare against.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from stipgraph.datasets.synth.scene import simulate_scene
from stipgraph.datasets.synth.stip_writer import write_stip
from stipgraph.datasets.synth.writers import write_jaad, write_pie
from stipgraph.errors import InputError

FORMATS = ("jaad", "stip", "pie")
DEFAULTS = {  # fps, frames, width, height
    "jaad": (30.0, 120, 320, 180),
    "pie": (30.0, 120, 320, 180),
    "stip": (20.0, 100, 320, 200),
}
REPORT_NAME = "synthetic_report.json"


def scene_seed(seed: int, index: int, format: str) -> np.random.Generator:
    """The random generator of the index-th video of a dataset."""
    return np.random.default_rng([int(seed), int(index), FORMATS.index(format)])


def generate(
    format: str,
    out: Path,
    videos: int = 4,
    seed: int = 0,
    frames: int | None = None,
    width: int | None = None,
    height: int | None = None,
    write_videos: bool = True,
    overwrite: bool = False,
) -> Path:
    """Write a synthetic `format` dataset root at `out` and return it.

    Defaults: 120 frames at 320x180 (30 fps JAAD/PIE) or 100 frames at 320x200 (20 fps STIP). The same
    arguments give byte-identical annotation files and identical decoded frames. `out` must be
    empty or absent; with `overwrite`, an earlier synthetic root there is replaced.
    """
    if format not in FORMATS:
        raise InputError(f"unknown synthetic format {format!r}; expected one of {list(FORMATS)}")
    fps, default_frames, default_width, default_height = DEFAULTS[format]
    frames = default_frames if frames is None else int(frames)
    width = default_width if width is None else int(width)
    height = default_height if height is None else int(height)
    if videos < 1 or frames < 2 or width < 16 or height < 16:
        raise InputError(f"need at least 1 video of 2 frames of 16x16 pixels, "
                         f"got {videos} x {frames} x {width}x{height}")
    if width % 2 or height % 2:
        raise InputError(f"video size {width}x{height} must be even for the mp4v encoder")
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        if not (overwrite and (out / REPORT_NAME).exists()):
            raise InputError("output folder is not empty (pass overwrite for an earlier synthetic root)", out)
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    scenes = [simulate_scene(scene_seed(seed, i, format), frames, fps, width, height) for i in range(videos)]
    writer = {"jaad": write_jaad, "stip": write_stip, "pie": write_pie}[format]
    per_video = writer(out, scenes, videos=write_videos)
    report = {
        "format": format, "seed": int(seed), "videos": int(videos), "frames": frames, "fps": fps,
        "width": width, "height": height, "per_video": per_video, "totals": _totals(format, per_video),
    }
    (out / REPORT_NAME).write_text(json.dumps(report, indent=1, sort_keys=True) + "\n", encoding="utf-8")
    return out


def _totals(format: str, per_video: dict) -> dict:
    if format == "jaad":
        behaviour = sum(v["behaviour_frames"] for v in per_video.values())
        crossing = sum(v["crossing_frames"] for v in per_video.values())
        tracks = {k: sum(v["track_counts"][k] for v in per_video.values()) for k in ("beh", "ped", "people")}
        return {"tracks": tracks, "behaviour_frames": behaviour, "crossing_frames": crossing,
                "crossing_fraction": crossing / behaviour if behaviour else 0.0}
    if format == "pie":
        boxes = sum(v["pedestrian_boxes"] for v in per_video.values())
        crossing = sum(v["crossing_boxes"] for v in per_video.values())
        objects: dict[str, int] = {}
        for v in per_video.values():
            for kind, count in v["objects"].items():
                objects[kind] = objects.get(kind, 0) + count
        return {"pedestrian_tracks": sum(v["pedestrian_tracks"] for v in per_video.values()),
                "pedestrian_boxes": boxes, "crossing_boxes": crossing,
                "crossing_fraction": crossing / boxes if boxes else 0.0, "objects": objects}
    gt = sum(v["front"]["gt_boxes"] for v in per_video.values())
    crossing = sum(v["front"]["gt_crossing_boxes"] for v in per_video.values())
    return {"front_tracks": sum(v["front"]["tracks"] for v in per_video.values()), "gt_boxes": gt,
            "gt_crossing_boxes": crossing, "crossing_fraction": crossing / gt if gt else 0.0}


def read_report(root: Path) -> dict:
    """The generator's report of a synthetic root."""
    path = Path(root) / REPORT_NAME
    if not path.exists():
        raise InputError("not a synthetic root: no report file", path)
    return json.loads(path.read_text(encoding="utf-8"))
