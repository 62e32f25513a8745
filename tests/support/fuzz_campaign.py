"""The fuzz campaign: the annotation files of real (bundled JAAD) and synthetic (STIP, PIE) roots,
mutated in turn and fed to their readers -> a summary of how each input was judged.

Every mutated input must either parse to valid records or raise a one-line InputError naming the
mutated file; anything else (another exception, an invalid record, a hang) is a failure.
`benchmarks/fuzz.py` runs it from the command line.
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any, Callable

import numpy as np

from stipgraph.datasets import jaad, pie, stip, stip_masks
from stipgraph.datasets.manifest import load_manifest
from stipgraph.datasets.synth import generate
from stipgraph.sample_data import unpack_bundled_jaad
from support.mutate import mutate
from support.oracles import Sandbox, judge, split_problems, video_problems

JAAD_VIDEOS = ("video_0207", "video_0246", "video_0323", "video_0283")
"""Short real videos covering every track kind: 0207 behaviour only (60 frames), 0246 behaviour and
bystander, 0323 bystanders and groups, 0283 all three kinds."""


@dataclass
class Target:
    """One file to mutate and the reader call that must cope with it."""

    fmt: str  # dataset: jaad, stip, pie
    kind: str  # role of the file: annotations, attributes, traffic, vehicle, splits, ...
    relative: str  # path inside the dataset root
    read: Callable[[Path], Any]  # root -> result
    check: Callable[[Any], list[str]]  # result -> problems
    original: bytes = b""


def _video_check(video_id: str, manifest: dict | None) -> Callable[[Any], list[str]]:
    def check(video: Any) -> list[str]:
        problems = video_problems(video, manifest)
        if video.video_id != video_id:
            problems.append(f"video id {video.video_id!r}, expected {video_id!r}")
        return problems

    return check


def jaad_targets(source: Path, videos: tuple[str, ...] = JAAD_VIDEOS) -> list[Target]:
    """The five annotation files of each video in `videos`, and the default split files."""
    manifest = load_manifest("jaad")
    targets = []
    for video_id in videos:
        for kind in ("annotations", "attributes", "traffic", "vehicle", "appearance"):
            relative = str(jaad.annotation_path(Path(), kind, video_id))
            targets.append(
                Target(
                    "jaad",
                    kind,
                    relative,
                    lambda root, video_id=video_id: jaad.read_video(root, video_id),
                    _video_check(video_id, manifest),
                )
            )
    all_videos = jaad.list_videos(source)
    for split in ("train", "val"):
        targets.append(
            Target(
                "jaad",
                "splits",
                f"split_ids/default/{split}.txt",
                lambda root: jaad.read_splits(root, "default"),
                lambda splits: split_problems(splits, all_videos, manifest["splits"]),
            )
        )
    for target in targets:
        target.original = (source / target.relative).read_bytes()
    return targets


def _videos_check(manifest: dict) -> Callable[[Any], list[str]]:
    def check(videos: list[Any]) -> list[str]:
        return [problem for video in videos for problem in video_problems(video, manifest)]

    return check


def _instance_check(masks: bool) -> Callable[[Any], list[str]]:
    def check(result: Any) -> list[str]:
        problems = []
        for class_id, array in result:
            array = np.asarray(array)
            if not isinstance(class_id, int) or class_id < 0:
                problems.append(f"class id {class_id!r}")
            if masks and (array.ndim != 2 or array.dtype != bool):
                problems.append(f"class {class_id}: mask {array.shape} {array.dtype}, expected 2-D bool")
            if not masks and (array.ndim != 2 or array.shape[1] != 4 or not np.isfinite(array).all()):
                problems.append(f"class {class_id}: boxes {array.shape} not finite (n, 4)")
        return problems[:5]

    return check


def stip_targets(source: Path) -> list[Target]:
    """Every annotation, segment, mapping and split file of a synthetic STIP root, and one
    instance box and mask file; sequence files are read through every annotation source."""
    manifest = load_manifest("stip")
    front = manifest["front_camera"]
    targets = []
    for seq in stip.list_videos(source):
        sources = [s for s in manifest["annotation_sources"] if stip.annotation_path(source, seq, s, front).exists()]

        def read(root: Path, seq: str = seq, sources: list[str] = sources) -> list[Any]:
            return [stip.read_video(root, seq, source=name) for name in sources]

        for path in sorted((source / seq).glob("*")):
            if path.is_file() and path.suffix in (".json", ".txt", ".pkl"):
                kind = {".json": "annotations", ".txt": "segments", ".pkl": "mapping"}[path.suffix]
                targets.append(Target("stip", kind, str(path.relative_to(source)), read, _videos_check(manifest)))
        for suffix, reader, masks in (("box", stip_masks.read_instance_boxes, False), ("segm", stip_masks.read_instances, True)):
            files = sorted((source / seq).glob(f"instances/*/*/*_{suffix}.npy"))
            if files:
                frame = int(files[0].name.split("_")[0]) - 1
                targets.append(
                    Target(
                        "stip",
                        f"instances_{suffix}",
                        str(files[0].relative_to(source)),
                        lambda root, seq=seq, frame=frame, reader=reader: reader(root, seq, frame),
                        _instance_check(masks),
                    )
                )
    if (source / "splits.json").exists():
        videos = stip.list_videos(source)
        targets.append(
            Target(
                "stip",
                "splits",
                "splits.json",
                lambda root: [stip.read_splits(root, t) for t in manifest["split_types"]],
                lambda result: [p for splits in result for p in split_problems(splits, videos, manifest["splits"])],
            )
        )
    return targets


def pie_targets(source: Path) -> list[Target]:
    """The annotation, attribute and OBD files of every video of a synthetic PIE root."""
    manifest = load_manifest("pie")
    targets = []
    for video_id in pie.list_videos(source):
        for kind in ("annotations", "attributes", "vehicle"):
            relative = str(pie.annotation_path(Path(), kind, video_id))
            targets.append(
                Target(
                    "pie",
                    kind,
                    relative,
                    lambda root, video_id=video_id: [pie.read_video(root, video_id)],
                    _videos_check(manifest),
                )
            )
    return targets


def synthetic_targets(fmt: str, workdir: Path, seed: int) -> tuple[Path, list[Target]]:
    """A two-video synthetic `fmt` root (no video files) and its targets."""
    source = generate(fmt, workdir / f"source_{fmt}", 2, seed, write_videos=False)
    targets = {"stip": stip_targets, "pie": pie_targets}[fmt](source)
    for target in targets:
        target.original = (source / target.relative).read_bytes()
    return source, targets


def run(
    count: int, seconds: float, seed: int, formats: tuple[str, ...], timeout: float = 10.0, max_examples: int = 20
) -> dict[str, Any]:
    """Fuzz the readers of `formats` until `count` inputs ran or `seconds` passed: formats take
    turns, and each format's files take turns."""
    start = time.perf_counter()
    summary: dict[str, Any] = {"tried": 0, "parsed_ok": 0, "rejected_cleanly": 0, "failures": 0}
    breakdown: dict[str, dict[str, Any]] = {}
    examples: list[dict[str, Any]] = []
    slowest = (0.0, "")
    with tempfile.TemporaryDirectory(prefix="stipgraph-fuzz-") as tmp:
        pools: list[tuple[Sandbox, list[Target]]] = []
        for fmt in formats:
            if fmt == "jaad":
                bundled = unpack_bundled_jaad(Path(tmp) / "bundled")
                pools.append((Sandbox(bundled, Path(tmp) / "jaad"), jaad_targets(bundled)))
                continue
            source, targets = synthetic_targets(fmt, Path(tmp), seed)
            pools.append((Sandbox(source, Path(tmp) / fmt), targets))
        pools = [(sandbox, targets) for sandbox, targets in pools if targets]
        if not pools:
            raise SystemExit("no reader to fuzz")
        for index in range(count):
            if time.perf_counter() - start > seconds:
                break
            sandbox, targets = pools[index % len(pools)]
            target = targets[(index // len(pools)) % len(targets)]
            mutation = mutate(target.original, seed * 1_000_003 + index)
            path = sandbox.write(target.relative, mutation.data)
            try:
                outcome = judge(partial(target.read, sandbox.root), path, target.check, timeout)
            finally:
                sandbox.restore(target.relative)
            summary["tried"] += 1
            key = {"parsed": "parsed_ok", "rejected": "rejected_cleanly", "failed": "failures"}[outcome.status]
            summary[key] += 1
            entry = breakdown.setdefault(target.fmt, {"tried": 0, "parsed_ok": 0, "rejected_cleanly": 0, "failures": 0})
            entry["tried"] += 1
            entry[key] += 1
            kinds = entry.setdefault("by_file", {})
            kinds.setdefault(target.kind, {"tried": 0, "parsed_ok": 0, "rejected_cleanly": 0, "failures": 0})
            kinds[target.kind]["tried"] += 1
            kinds[target.kind][key] += 1
            if outcome.seconds > slowest[0]:
                slowest = (outcome.seconds, f"{target.relative} seed {mutation.seed} {list(mutation.operators)}")
            if outcome.status == "failed" and len(examples) < max_examples:
                examples.append(
                    {
                        "file": target.relative,
                        "seed": mutation.seed,
                        "operators": list(mutation.operators),
                        "problems": outcome.problems[:3],
                    }
                )
    summary["seconds"] = round(time.perf_counter() - start, 2)
    summary["per_format"] = breakdown
    summary["slowest_input"] = {"seconds": round(slowest[0], 3), "input": slowest[1]}
    if examples:
        summary["failure_examples"] = examples
    return summary
