"""Fuzz tests of the dataset readers: mutated real JAAD files (and hypothesis-drawn values) must
parse to valid records or raise a one-line InputError naming the file; plus tests of the oracles."""

from __future__ import annotations

import json
import math
import os
import re
import resource
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from support import mutate, mutate_structure, nasty, oracles

from stipgraph.datasets import jaad, stip_masks
from stipgraph.datasets.manifest import load_manifest
from stipgraph.datasets.records import Track, Video
from stipgraph.errors import InputError

MANIFEST = load_manifest("jaad")
VIDEOS = ("video_0207", "video_0323")
"""Short real videos: 0207 holds a behaviour track (60 frames), 0323 bystanders and group boxes."""
FUZZ = settings(max_examples=80, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])


@dataclass
class Target:
    """One real file to mutate and the reader call that must cope with it."""

    relative: str
    read: Callable[[Path], Any]
    check: Callable[[Any], list[str]]
    original: bytes = field(repr=False)


class Targets(list):
    """The fuzz targets; a short repr keeps hypothesis reports readable."""

    def __repr__(self) -> str:
        return f"<{len(self)} targets: {', '.join(t.relative for t in self)}>"

    def _repr_pretty_(self, printer: Any, cycle: bool) -> None:
        printer.text(repr(self))


@pytest.fixture(scope="module")
def sandbox(jaad_root: Path, tmp_path_factory: pytest.TempPathFactory) -> oracles.Sandbox:
    return oracles.Sandbox(jaad_root, tmp_path_factory.mktemp("fuzz") / "jaad")


@pytest.fixture(scope="module")
def targets(jaad_root: Path) -> Targets:
    found = []
    for video_id in VIDEOS:
        for kind in ("annotations", "attributes", "traffic", "vehicle", "appearance"):
            relative = str(jaad.annotation_path(Path(), kind, video_id))

            def check(video: Video, video_id: str = video_id) -> list[str]:
                return oracles.video_problems(video, MANIFEST) + ([] if video.video_id == video_id else ["video id"])

            found.append(
                Target(
                    relative,
                    lambda root, video_id=video_id: jaad.read_video(root, video_id),
                    check,
                    (jaad_root / relative).read_bytes(),
                )
            )
    videos = jaad.list_videos(jaad_root)
    relative = "split_ids/default/val.txt"
    found.append(
        Target(
            relative,
            lambda root: jaad.read_splits(root),
            lambda splits: oracles.split_problems(splits, videos, MANIFEST["splits"]),
            (jaad_root / relative).read_bytes(),
        )
    )
    return Targets(found)


def run_case(sandbox: oracles.Sandbox, target: Target, data: bytes) -> oracles.Outcome:
    path = sandbox.write(target.relative, data)
    try:
        return oracles.judge(lambda: target.read(sandbox.root), path, target.check, timeout=10.0)
    finally:
        sandbox.restore(target.relative)


# ---------------------------------------------------------------- the readers under mutation


def test_unmutated_files_parse(sandbox: oracles.Sandbox, targets: Targets) -> None:
    for target in targets:
        outcome = run_case(sandbox, target, target.original)
        assert outcome.status == "parsed", (target.relative, outcome.problems)


@pytest.mark.parametrize("index", range(len(VIDEOS) * 5 + 1))
def test_every_operator_on_every_file(sandbox: oracles.Sandbox, targets: Targets, index: int) -> None:
    target = targets[index]
    fmt = mutate.sniff(target.original)
    failures, statuses = [], set()
    for operator in mutate.operators(fmt):
        for seed in (1, 2):
            mutation = mutate.mutate(target.original, seed, rounds=1, only=[operator])
            outcome = run_case(sandbox, target, mutation.data)
            statuses.add(outcome.status)
            if outcome.status == "failed":
                failures.append((operator, seed, outcome.problems[:2]))
    assert failures == []
    assert statuses == {"parsed", "rejected"}


@FUZZ
@given(seed=st.integers(0, 2**63), pick=st.integers(0, 10**6))
def test_random_mutations(sandbox: oracles.Sandbox, targets: Targets, seed: int, pick: int) -> None:
    target = targets[pick % len(targets)]
    mutation = mutate.mutate(target.original, seed)
    outcome = run_case(sandbox, target, mutation.data)
    assert outcome.status != "failed", (target.relative, mutation.operators, outcome.problems)


VALUES = st.one_of(
    st.text(max_size=30),
    st.integers().map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.sampled_from(nasty.NASTY_STRINGS),
    st.sampled_from(sorted({w for words in MANIFEST["vocabularies"].values() for w in words})),
)


@FUZZ
@given(data=st.data())
def test_drawn_values_in_any_field(sandbox: oracles.Sandbox, targets: Targets, data: st.DataObject) -> None:
    """Arbitrary text (control characters, huge numbers, other vocabularies' words) in 1-3 fields."""
    target = data.draw(st.sampled_from([t for t in targets if t.relative.endswith(".xml")]))
    root = ET.fromstring(target.original)
    fields = mutate_structure._xml_fields(root)
    for _ in range(data.draw(st.integers(1, 3))):
        key = data.draw(st.sampled_from(sorted(fields)))
        element = data.draw(st.sampled_from(fields[key]))
        value = data.draw(VALUES)
        if key[1] == "#text":
            element.text = value
        else:
            element.set(key[1][1:], value)
    outcome = run_case(sandbox, target, ET.tostring(root))
    assert outcome.status != "failed", (target.relative, outcome.problems)


@FUZZ
@given(
    width=st.integers(1, 3000),
    height=st.integers(1, 3000),
    corners=st.lists(st.floats(-5000, 5000, allow_nan=False), min_size=4, max_size=4),
)
def test_boxes_are_clipped_into_the_image(
    sandbox: oracles.Sandbox, targets: Targets, width: int, height: int, corners: list[float]
) -> None:
    target = next(t for t in targets if t.relative == "annotations/video_0323.xml")
    x1, x2 = sorted(corners[:2])
    y1, y2 = sorted(corners[2:])
    root = ET.fromstring(target.original)
    root.find("meta/task/original_size/width").text = str(width)
    root.find("meta/task/original_size/height").text = str(height)
    box = root.find("track/box")
    box.attrib.update(xtl=repr(x1), ytl=repr(y1), xbr=repr(x2), ybr=repr(y2))
    track_id = box.find("attribute[@name='id']").text
    sandbox.write(target.relative, ET.tostring(root))
    try:
        video = jaad.read_video(sandbox.root, "video_0323")
    finally:
        sandbox.restore(target.relative)
    assert oracles.video_problems(video, MANIFEST) == []
    clipped = (min(max(x1, 0), width), min(max(y1, 0), height), min(max(x2, 0), width), min(max(y2, 0), height))
    tracks = {t.track_id: t for t in video.tracks}
    frame = int(box.get("frame"))
    kept = track_id in tracks and frame in tracks[track_id].frames
    if clipped == (x1, y1, x2, y2):
        assert kept
    else:
        assert video.clipped_boxes >= 1
        assert kept == (clipped[2] - clipped[0] >= 1 and clipped[3] - clipped[1] >= 1)
    if kept:
        row = tracks[track_id].boxes[list(tracks[track_id].frames).index(frame)]
        assert row.tolist() == pytest.approx(np.asarray(clipped, dtype=np.float32).tolist())


# ---------------------------------------------------------------- the mutation library


@pytest.mark.parametrize(
    "fmt, sample",
    [
        ("xml", b'<a x="1"><b y="2.5">t</b><b y="nan">u</b><c><d>3</d></c></a>'),
        ("json", b'{"videos": [{"id": "v1", "boxes": [[1, 2, 3, 4], [5, 6, 7, 8]]}], "fps": 30.0}'),
        ("text", b"video_0001\nvideo_0002\n"),
    ],
)
def test_every_operator_runs_and_is_deterministic(fmt: str, sample: bytes) -> None:
    assert mutate.sniff(sample) == fmt
    for operator in mutate.operators(fmt):
        outputs = set()
        for seed in range(6):
            first = mutate.mutate(sample, seed, rounds=2, only=[operator])
            again = mutate.mutate(sample, seed, rounds=2, only=[operator])
            assert first == again and isinstance(first.data, bytes)
            assert first.operators == (operator, operator) and first.seed == seed
            outputs.add(first.data)
        assert outputs != {sample}, operator


def test_mixed_mutations_are_deterministic_and_varied(targets: Targets) -> None:
    original = targets[0].original
    outputs = [mutate.mutate(original, seed).data for seed in range(40)]
    assert outputs == [mutate.mutate(original, seed).data for seed in range(40)]
    assert len(set(outputs)) >= 38
    kinds = {op for seed in range(300) for op in mutate.mutate(original, seed).operators}
    assert kinds == set(mutate.operators("xml"))


def depth(element: ET.Element) -> int:
    best, stack = 0, [(element, 1)]
    while stack:
        node, level = stack.pop()
        best = max(best, level)
        stack.extend((child, level + 1) for child in node)
    return best


def test_specific_operators_do_what_they_say() -> None:
    sample = b'<a x="1"><b y="2">t</b></a>'
    deep = [depth(ET.fromstring(mutate.mutate(sample, s, 1, ["deep_nesting"]).data)) for s in range(12)]
    assert max(deep) >= 1000
    assert mutate.mutate(sample, 0, 1, ["empty"]).data == b""
    utf16 = mutate.mutate(sample, 0, 1, ["utf16"]).data
    assert utf16.decode("utf-16-be" if utf16[:1] == b"\x00" else "utf-16").strip("\ufeff") == sample.decode()
    with pytest.raises(UnicodeDecodeError):
        mutate.mutate(sample, 3, 1, ["latin1_odd"]).data.decode("utf-8")
    truncated = mutate.mutate(sample, 0, 1, ["truncate"]).data
    assert sample.startswith(truncated) and len(truncated) < len(sample)
    nested = mutate.mutate(b'{"a": [1]}', 0, 1, ["deep_nesting"]).data
    try:
        json.loads(nested)
    except RecursionError:
        pass
    assert nested.count(b"[") + nested.count(b"{") >= 10
    with pytest.raises(ValueError):
        mutate.apply(sample, "no_such_operator", mutate.random.Random(0))


# ---------------------------------------------------------------- the oracles


def good_video() -> Video:
    track = Track(
        track_id="t",
        kind="beh",
        frames=np.array([0, 2], dtype=np.int32),
        boxes=np.array([[0, 0, 5, 5], [1, 1, 10, 10]], dtype=np.float32),
        occlusion=np.array([0, 2], dtype=np.int8),
        behaviour={"cross": np.array([1, -1], dtype=np.int8), "action": np.array([0, 1], dtype=np.int8)},
        attributes={"crossing_point": 2, "crossing": 1, "age": 3},
    )
    context = {"vehicle_action": np.zeros(4, dtype=np.int8), "traffic_known": np.ones(4, dtype=np.int8)}
    return Video("v", 4, 10, 10, 30.0, [track], context=context, scene={"weather": -1})


BREAKAGES: dict[str, Callable[[Video], None]] = {
    "unsorted frames": lambda v: setattr(v.tracks[0], "frames", np.array([2, 0], dtype=np.int32)),
    "duplicate frames": lambda v: setattr(v.tracks[0], "frames", np.array([1, 1], dtype=np.int32)),
    "frame past the end": lambda v: setattr(v.tracks[0], "frames", np.array([0, 4], dtype=np.int32)),
    "float frames": lambda v: setattr(v.tracks[0], "frames", np.array([0.0, 2.0])),
    "nan box": lambda v: v.tracks[0].boxes.__setitem__((0, 1), math.nan),
    "box outside": lambda v: v.tracks[0].boxes.__setitem__((1, 2), 10.5),
    "inverted box": lambda v: v.tracks[0].boxes.__setitem__((0, 0), 6.0),
    "short boxes": lambda v: setattr(v.tracks[0], "boxes", v.tracks[0].boxes[:1]),
    "short occlusion": lambda v: setattr(v.tracks[0], "occlusion", v.tracks[0].occlusion[:1]),
    "occlusion 3": lambda v: v.tracks[0].occlusion.__setitem__(0, 3),
    "behaviour out of vocabulary": lambda v: v.tracks[0].behaviour["action"].__setitem__(0, 2),
    "action -1": lambda v: v.tracks[0].behaviour["action"].__setitem__(0, -1),
    "crossing_point off the video": lambda v: v.tracks[0].attributes.__setitem__("crossing_point", -7),
    "crossing 5": lambda v: v.tracks[0].attributes.__setitem__("crossing", 5),
    "age out of vocabulary": lambda v: v.tracks[0].attributes.__setitem__("age", 4),
    "nan attribute": lambda v: v.tracks[0].attributes.__setitem__("x", math.nan),
    "unknown kind": lambda v: setattr(v.tracks[0], "kind", "car"),
    "empty id": lambda v: setattr(v.tracks[0], "track_id", ""),
    "duplicate ids": lambda v: v.tracks.append(v.tracks[0]),
    "context length": lambda v: v.context.__setitem__("vehicle_action", np.zeros(3)),
    "context value": lambda v: v.context["vehicle_action"].__setitem__(0, 9),
    "known flag 2": lambda v: v.context["traffic_known"].__setitem__(0, 2),
    "scene value": lambda v: v.scene.__setitem__("weather", 9),
    "zero frames": lambda v: setattr(v, "n_frames", 0),
    "negative clipped": lambda v: setattr(v, "clipped_boxes", -1),
}


def test_video_oracle_accepts_a_good_video() -> None:
    assert oracles.video_problems(good_video(), MANIFEST) == []


@pytest.mark.parametrize("name", sorted(BREAKAGES))
def test_video_oracle_catches(name: str) -> None:
    video = good_video()
    BREAKAGES[name](video)
    assert oracles.video_problems(video, MANIFEST) != []


def test_error_oracle_and_judge(tmp_path: Path) -> None:
    path = tmp_path / "f.xml"
    assert oracles.error_problems(InputError("bad", path, "line 1"), path) == []
    assert oracles.error_problems(ValueError("bad"), path) != []
    assert oracles.error_problems(InputError("bad\nworse", path), path) != []
    assert oracles.error_problems(InputError("bad", tmp_path / "other.xml"), path) != []
    assert oracles.error_problems(InputError("x" * 5000, path), path) != []

    def raise_input() -> None:
        raise InputError("bad", path)

    def crash() -> None:
        raise KeyError("id")

    def hang() -> None:
        time.sleep(5)

    assert oracles.judge(raise_input, path, lambda r: []).status == "rejected"
    assert oracles.judge(crash, path, lambda r: []).status == "failed"
    assert oracles.judge(lambda: 1, path, lambda r: ["wrong"]).status == "failed"
    assert oracles.judge(lambda: 1, path, lambda r: []).status == "parsed"
    start = time.perf_counter()
    outcome = oracles.judge(hang, path, lambda r: [], timeout=0.2)
    assert outcome.status == "failed" and "hang" in outcome.problems[0]
    assert time.perf_counter() - start < 2


def test_split_oracle() -> None:
    assert oracles.split_problems({"v1": "train"}, ["v1"], ["train", "val"]) == []
    assert oracles.split_problems({"v2": "train"}, ["v1"], ["train"]) != []
    assert oracles.split_problems({"v1": "dev"}, ["v1"], ["train"]) != []
    assert oracles.split_problems([("v1", "train")], ["v1"], ["train"]) != []


def test_sandbox_restores_files(sandbox: oracles.Sandbox, jaad_root: Path) -> None:
    relative = "annotations/video_0207.xml"
    path = sandbox.write(relative, b"junk")
    assert path.read_bytes() == b"junk" and not path.is_symlink()
    assert (jaad_root / relative).read_bytes() != b"junk"
    sandbox.restore(relative)
    assert path.is_symlink() and path.read_bytes() == (jaad_root / relative).read_bytes()


# ---------------------------------------------------------------- STIP and PIE readers: bugs the fuzzer found


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Two-video synthetic STIP and PIE roots (annotations only)."""
    from stipgraph.datasets import synth

    base = tmp_path_factory.mktemp("synthetic")
    return {fmt: synth.generate(fmt, base / fmt, 2, 0, write_videos=False) for fmt in ("stip", "pie")}


def copy_root(source: Path, dest: Path) -> Path:
    import shutil

    return Path(shutil.copytree(source, dest, symlinks=False))


def expect_clean(read: Callable[[], Any], path: Path, manifest_name: str) -> None:
    outcome = oracles.judge(
        read, path, lambda videos: [p for v in videos for p in oracles.video_problems(v, load_manifest(manifest_name))]
    )
    assert outcome.status != "failed", outcome.problems


def test_pie_unknown_encoding_declaration(synthetic: dict[str, Path], tmp_path: Path) -> None:
    from stipgraph.datasets import pie

    root = copy_root(synthetic["pie"], tmp_path / "pie")
    video_id = pie.list_videos(root)[0]
    path = pie.annotation_path(root, "annotations", video_id)
    path.write_bytes(b'<?xml version="1.0" encoding="bogus"?>' + path.read_bytes())
    expect_clean(lambda: [pie.read_video(root, video_id)], path, "pie")


def test_pie_frame_attribute_off_the_video(synthetic: dict[str, Path], tmp_path: Path) -> None:
    from stipgraph.datasets import pie

    root = copy_root(synthetic["pie"], tmp_path / "pie")
    video_id = pie.list_videos(root)[0]
    path = pie.annotation_path(root, "attributes", video_id)
    text = path.read_text()
    path.write_text(text.replace('critical_point="', 'critical_point="-116" x="', 1))
    expect_clean(lambda: [pie.read_video(root, video_id)], path, "pie")


def test_pie_traffic_light_with_every_box_clipped_away(synthetic: dict[str, Path], tmp_path: Path) -> None:
    from stipgraph.datasets import pie

    root = copy_root(synthetic["pie"], tmp_path / "pie")
    video_id = pie.list_videos(root)[0]
    path = pie.annotation_path(root, "annotations", video_id)
    text = path.read_text()
    width = text[text.index("<width>") : text.index("</width>") + len("</width>")]
    path.write_text(text.replace(width, "<width>1</width>"))
    expect_clean(lambda: [pie.read_video(root, video_id)], path, "pie")


def test_stip_npy_header_with_an_open_bracket(synthetic: dict[str, Path], tmp_path: Path) -> None:
    from stipgraph.datasets import stip

    root = copy_root(synthetic["stip"], tmp_path / "stip")
    seq = stip.list_videos(root)[0]
    path = sorted(root.glob(f"{seq}/instances/*/*/*_segm.npy"))[0]
    data = path.read_bytes()
    path.write_bytes(data.replace(b",)", b", ", 1))  # same length; tokenize then raises TokenError
    frame = int(path.name.split("_")[0]) - 1
    outcome = oracles.judge(lambda: stip_masks.read_instances(root, seq, frame), path, lambda result: [])
    assert outcome.status != "failed", outcome.problems


def test_stip_error_in_gt_file_names_the_gt_file(synthetic: dict[str, Path], tmp_path: Path) -> None:
    from stipgraph.datasets import stip

    root = copy_root(synthetic["stip"], tmp_path / "stip")
    seq = stip.list_videos(root)[0]
    path = stip.annotation_path(root, seq, "gt", "idx00")
    interpolated = json.loads(stip.annotation_path(root, seq, "interpolated", "idx00").read_text())["frames"]
    document = json.loads(path.read_text())
    key = next(k for k, objects in document["frames"].items() if objects and k not in interpolated)
    document["frames"][key][0]["box"] = True  # a gt-only frame, merged into the interpolated source
    path.write_text(json.dumps(document))
    expect_clean(lambda: [stip.read_video(root, seq)], path, "stip")


def read_with_memory_cap(fmt: str, root: Path, video_id: str, cap_bytes: int = 1 << 30) -> str:
    """Read one video in a child process whose address space is capped: a reader that allocates
    gigabytes for a one-field change dies with MemoryError there instead of swapping this machine."""
    code = (
        f"from stipgraph.datasets import {fmt}\n"
        "from stipgraph.errors import InputError\n"
        "try:\n"
        f"    {fmt}.read_video({str(root)!r}, {video_id!r})\n"
        "except InputError as error:\n"
        "    print('rejected:', error)\n"
        "else:\n"
        "    print('parsed')\n"
    )

    def cap() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (cap_bytes, cap_bytes))

    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    result = subprocess.run(
        [sys.executable, "-c", code], preexec_fn=cap, capture_output=True, text=True, env=env, timeout=60
    )
    assert result.returncode == 0, result.stderr[-600:]
    return result.stdout.strip()


def test_huge_frame_counts_are_refused_without_allocating(
    jaad_root: Path, synthetic: dict[str, Path], tmp_path: Path
) -> None:
    from stipgraph.datasets import pie, stip

    jaad_copy = oracles.Sandbox(jaad_root, tmp_path / "jaad")
    main = "annotations/video_0207.xml"
    jaad_copy.write(main, (jaad_root / main).read_bytes().replace(b"<size>60</size>", b"<size>2e9</size>"))
    assert read_with_memory_cap("jaad", jaad_copy.root, "video_0207").startswith(f"rejected: {jaad_copy.root / main}")

    pie_root = copy_root(synthetic["pie"], tmp_path / "pie")
    video_id = pie.list_videos(pie_root)[0]
    path = pie.annotation_path(pie_root, "annotations", video_id)
    path.write_text(re.sub(r"<size>\d+</size>", "<size>2000000000</size>", path.read_text(), count=1))
    assert read_with_memory_cap("pie", pie_root, video_id).startswith(f"rejected: {path}")

    stip_root = copy_root(synthetic["stip"], tmp_path / "stip")
    seq = stip.list_videos(stip_root)[0]
    path = stip.annotation_path(stip_root, seq, "gt", "idx98")
    document = json.loads(path.read_text())
    document["frames"]["999999999"] = document["frames"].pop(next(iter(document["frames"])))
    path.write_text(json.dumps(document))
    assert read_with_memory_cap("stip", stip_root, seq).startswith(f"rejected: {path}")
