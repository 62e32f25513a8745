"""What the appearance groups add to a geometry extraction of a JAAD root, as one JSON object.

    python benchmarks/appearance_cost.py --root /path/to/JAAD --repeat 3

In one process, video by video and interleaved (so a busy machine slows both sides alike), the
CPU seconds (`time.process_time`) of each step of `run_features` with the appearance folder and
without it (a symlinked copy of the root that lacks `annotations_appearance/`): reading the
video (`read_video`), the geometry features (`extract_video`, the same either way, timed once),
the group arrays (`group_arrays`) and writing the video's part file (`write_video_part`, with
and without the two datasets per track) and joining the parts into `X.h5` (`assemble_cache`).
`extra_percent` = the added seconds over the seconds without them.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

from stipgraph.cache.schema import APPEARANCE_GROUPS
from stipgraph.cache.writer import assemble_cache, open_parts, root_attributes, write_video_part
from stipgraph.datasets import jaad
from stipgraph.extract.appearance import group_arrays
from stipgraph.extract.config import FeaturesConfig
from stipgraph.extract.geometry import extract_video, feature_mode
from stipgraph.extract.run import video_part


def without_appearance(root: Path, folder: Path) -> Path:
    """A root of symlinks to `root`'s folders but `annotations_appearance/`."""
    copy = folder / "root"
    copy.mkdir()
    for entry in root.iterdir():
        if entry.name != "annotations_appearance":
            os.symlink(entry.resolve(), copy / entry.name)
    return copy


def measure(root: Path, repeat: int) -> dict:
    """Per step, the least CPU seconds over `repeat` passes of all videos."""
    groups = tuple(APPEARANCE_GROUPS)
    cfg = FeaturesConfig(dataset="jaad", root=root, out=Path("unused.h5"), progress=False)
    mode = feature_mode(cfg)
    best: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as scratch:
        plain = without_appearance(root, Path(scratch))
        videos = jaad.list_videos(root)
        for _ in range(repeat):
            totals = dict.fromkeys(("read_with", "read_without", "features", "groups", "write_with",
                                    "write_without", "join_with", "join_without"), 0.0)
            parts_with = open_parts(Path(scratch) / "with.parts", "{}", groups)
            parts_without = open_parts(Path(scratch) / "without.parts", "{}")
            for video_id in videos:
                start = time.process_time()
                video = jaad.read_video(root, video_id)
                totals["read_with"] += time.process_time() - start
                start = time.process_time()
                jaad.read_video(plain, video_id)
                totals["read_without"] += time.process_time() - start
                start = time.process_time()
                features = extract_video(video, cfg)
                totals["features"] += time.process_time() - start
                start = time.process_time()
                arrays = {track.track_id: group_arrays(track, groups) for track in video.tracks}
                totals["groups"] += time.process_time() - start
                start = time.process_time()
                write_video_part(parts_without, video_part(video), features, mode, "x")
                totals["write_without"] += time.process_time() - start
                for track_id, values in arrays.items():
                    features["tracks"][track_id].update(values)
                start = time.process_time()
                write_video_part(parts_with, video_part(video), features, mode, "x", groups)
                totals["write_with"] += time.process_time() - start
            for side, folder, chosen in (("with", parts_with, groups), ("without", parts_without, ())):
                attributes = {**root_attributes(mode, "jaad", "{}", 30.0, groups=chosen), "config_hash": "x"}
                start = time.process_time()
                assemble_cache(folder, Path(scratch) / f"{side}.h5", videos, {}, attributes)
                totals[f"join_{side}"] += time.process_time() - start
                shutil.rmtree(folder, ignore_errors=True)
            best = {key: min(value, best.get(key, value)) for key, value in totals.items()}
    without = best["read_without"] + best["features"] + best["write_without"] + best["join_without"]
    added = (best["read_with"] - best["read_without"]) + best["groups"] + (best["write_with"] - best["write_without"]) \
        + (best["join_with"] - best["join_without"])
    return {"videos": len(videos), "repeat": repeat, "cpu_seconds": {k: round(v, 3) for k, v in best.items()},
            "without_groups_s": round(without, 3), "added_s": round(added, 3),
            "extra_percent": round(100.0 * added / without, 2)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, required=True, help="a JAAD root with annotations_appearance/")
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    print(json.dumps(measure(args.root, args.repeat), indent=1))


if __name__ == "__main__":
    main()
