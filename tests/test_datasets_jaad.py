"""Tests of the JAAD 2.0 reader: counts against an independent parse of the real XML, hand-made
fixtures for each quirk, and bad input that must end in a one-line InputError naming the file."""

from __future__ import annotations

import collections
import os
import re
import shutil
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from support.nasty import BILLION_LAUGHS, EXTERNAL_ENTITY
from support.oracles import error_problems, video_problems

from stipgraph.datasets import jaad
from stipgraph.datasets.manifest import load_manifest
from stipgraph.errors import InputError

MANIFEST = load_manifest("jaad")
VOCAB = MANIFEST["vocabularies"]


# ---------------------------------------------------------------- real data


@pytest.fixture(scope="module")
def real_videos(jaad_root: Path) -> dict[str, Any]:
    """Every video of the bundled JAAD root, read once."""
    return {video_id: jaad.read_video(jaad_root, video_id) for video_id in jaad.list_videos(jaad_root)}


TRACK = re.compile(rb'<track label="([^"]+)">(.*?)</track>', re.S)
BOX = re.compile(rb"<box [^>]*>")


def independent_counts(path: Path) -> dict[str, list[int]]:
    """label -> per-track box counts (outside=1 boxes left out), by regex over the raw file."""
    counts: dict[str, list[int]] = collections.defaultdict(list)
    for label, body in TRACK.findall(path.read_bytes()):
        boxes = [box for box in BOX.findall(body) if b'outside="1"' not in box]
        counts[label.decode()].append(len(boxes))
    return counts


def test_video_list_and_splits(jaad_root: Path) -> None:
    videos = jaad.list_videos(jaad_root)
    assert len(videos) == 206 == len(list((jaad_root / "annotations").glob("*.xml")))
    splits = jaad.read_splits(jaad_root)
    assert collections.Counter(splits.values()) == {"train": 177, "val": 29}
    for split in ("train", "val"):
        lines = (jaad_root / "split_ids" / "default" / f"{split}.txt").read_text().split()
        assert {v for v, s in splits.items() if s == split} == set(lines)
    assert set(splits) <= set(videos)


def test_tracks_and_boxes_match_an_independent_parse(jaad_root: Path, real_videos: dict[str, Any]) -> None:
    kinds = MANIFEST["track_labels"]
    totals_tracks: collections.Counter = collections.Counter()
    totals_boxes: collections.Counter = collections.Counter()
    for video_id, video in real_videos.items():
        expected = independent_counts(jaad.annotation_path(jaad_root, "annotations", video_id))
        got: dict[str, list[int]] = collections.defaultdict(list)
        for track in video.tracks:
            got[track.kind].append(track.n_frames)
        for label, lengths in expected.items():
            assert sorted(got[kinds[label]]) == sorted(lengths), (video_id, label)
            totals_tracks[kinds[label]] += len(lengths)
            totals_boxes[kinds[label]] += sum(lengths)
        assert sum(map(len, got.values())) == sum(map(len, expected.values())), video_id
    assert totals_tracks == {"beh": 372, "ped": 1185, "people": 47}
    assert totals_boxes == {"beh": 71_388, "ped": 144_076, "people": 7_200}
    assert sum(v.clipped_boxes for v in real_videos.values()) == 0


def test_crossing_fraction(jaad_root: Path, real_videos: dict[str, Any]) -> None:
    pattern = b'<attribute name="cross">crossing</attribute>'
    expected = sum((p.read_bytes().count(pattern) for p in (jaad_root / "annotations").glob("*.xml")))
    behaviour = [t for v in real_videos.values() for t in v.tracks if t.kind == "beh"]
    crossing = sum(int((t.behaviour["cross"] == 1).sum()) for t in behaviour)
    frames = sum(t.n_frames for t in behaviour)
    assert crossing == expected == 41_147
    assert frames == 71_388
    assert crossing / frames == pytest.approx(0.5764, abs=1e-4)


def test_per_track_attributes_join_by_id(jaad_root: Path, real_videos: dict[str, Any]) -> None:
    joined = 0
    for video_id, video in real_videos.items():
        root = ET.parse(jaad.annotation_path(jaad_root, "attributes", video_id)).getroot()
        records = {p.get("id"): p.attrib for p in root.findall("pedestrian")}
        behaviour = [t for t in video.tracks if t.kind == "beh"]
        assert {t.track_id for t in behaviour} == set(records), video_id
        for track in behaviour:
            record = records[track.track_id]
            assert track.old_id == record["old_id"]
            for name, value in record.items():
                if name in MANIFEST["integer_attributes"]:
                    assert track.attributes[name] == int(value), (track.track_id, name)
                elif name in VOCAB:
                    assert VOCAB[name][track.attributes[name]] == value, (track.track_id, name)
            joined += 1
        assert all(not t.attributes for t in video.tracks if t.kind != "beh")
    assert joined == 372


def test_frame_context_is_complete_and_matches_the_files(jaad_root: Path, real_videos: dict[str, Any]) -> None:
    for video_id, video in real_videos.items():
        assert video.context["traffic_known"].all() and video.context["vehicle_known"].all(), video_id
        assert all(len(values) == video.n_frames for values in video.context.values())
    video = real_videos["video_0207"]
    vehicle = ET.parse(jaad.annotation_path(jaad_root, "vehicle", "video_0207")).getroot()
    actions = [VOCAB["vehicle_action"].index(f.get("action")) for f in vehicle.findall("frame")]
    assert video.context["vehicle_action"].tolist() == actions
    traffic = ET.parse(jaad.annotation_path(jaad_root, "traffic", "video_0207")).getroot()
    assert video.context["ped_crossing"].tolist() == [int(f.get("ped_crossing")) for f in traffic.findall("frame")]
    assert VOCAB["road_type"][video.scene["road_type"]] == traffic.findtext("road_type")


def test_video_sizes_and_every_record_valid(jaad_root: Path, real_videos: dict[str, Any]) -> None:
    for video_id, video in real_videos.items():
        task = ET.parse(jaad.annotation_path(jaad_root, "annotations", video_id)).getroot().find("meta/task")
        assert video.n_frames == int(task.findtext("size"))
        size = (int(task.findtext("original_size/width")), int(task.findtext("original_size/height")))
        assert (video.width, video.height) == size
        assert video.fps == 30.0
        assert video_problems(video, MANIFEST) == [], video_id


# ---------------------------------------------------------------- hand-made fixtures

HEADER = (
    "<annotations><version>1.1</version><meta><task><id>1</id><name>{video}</name><size>{size}</size>"
    "<original_size><width>{width}</width><height>{height}</height></original_size>"
    "<video_attributes><time_of_day>daytime</time_of_day><weather>{weather}</weather>"
    "<location>street</location></video_attributes></task></meta>"
)
BEHAVIOUR = {"action": "walking", "look": "looking", "nod": "__undefined__", "hand_gesture": "__undefined__",
             "reaction": "__undefined__", "cross": "crossing"}  # fmt: skip
ATTRIBUTES = {"age": "adult", "crossing": "1", "crossing_point": "2", "decision_point": "-1", "designated": "D",
              "gender": "female", "group_size": "1", "intersection": "yes", "motion_direction": "LAT",
              "num_lanes": "2", "signalized": "NS", "traffic_direction": "TW"}  # fmt: skip


def box_xml(track_id: str, frame: Any, box: tuple = (10, 10, 20, 30), outside: str = "0", **attributes: str) -> str:
    x1, y1, x2, y2 = box
    children = {"id": track_id, "old_id": "p", "occlusion": "none", **attributes}
    inner = "".join(f'<attribute name="{k}">{v}</attribute>' for k, v in children.items() if v is not None)
    return (
        f'<box frame="{frame}" keyframe="1" occluded="0" outside="{outside}" '
        f'xtl="{x1}" ytl="{y1}" xbr="{x2}" ybr="{y2}">{inner}</box>'
    )


def track_xml(label: str, track_id: str, frames: list, **box_options: Any) -> str:
    extra = BEHAVIOUR if label == "pedestrian" else {}
    boxes = "".join(box_xml(track_id, f, **{**extra, **box_options}) for f in frames)
    return f'<track label="{label}">{boxes}</track>'


def write_video(
    root: Path,
    tracks: list[str],
    video: str = "video_0001",
    size: int = 10,
    width: int = 100,
    height: int = 50,
    weather: str = "clear",
    pedestrians: list[dict] | None = None,
) -> Path:
    """A one-video JAAD root with the given track XML snippets and matching side files."""
    kinds = ("annotations", "attributes", "traffic", "vehicle")
    paths = {kind: jaad.annotation_path(root, kind, video) for kind in kinds}
    for path in paths.values():
        path.parent.mkdir(parents=True, exist_ok=True)
    header = HEADER.format(video=video, size=size, width=width, height=height, weather=weather)
    paths["annotations"].write_text(header + "".join(tracks) + "</annotations>")
    if pedestrians is None:
        ids = re.findall(r'<track label="pedestrian"><box [^>]*><attribute name="id">([^<]+)<', "".join(tracks))
        pedestrians = [{**ATTRIBUTES, "id": i, "old_id": "p"} for i in ids]
    rows = "".join("<pedestrian " + " ".join(f'{k}="{v}"' for k, v in p.items()) + " />" for p in pedestrians)
    paths["attributes"].write_text(f"<ped_attributes>{rows}</ped_attributes>")
    frames = "".join(
        f'<frame id="{i}" ped_crossing="1" ped_sign="0" stop_sign="0" traffic_light="red" />' for i in range(size)
    )
    paths["traffic"].write_text(f"<traffic_scene><road_type>street</road_type>{frames}</traffic_scene>")
    actions = "".join(f'<frame id="{i}" action="stopped" />' for i in range(size))
    paths["vehicle"].write_text(f"<vehicle_info>{actions}</vehicle_info>")
    splits = root / "split_ids" / "default"
    splits.mkdir(parents=True, exist_ok=True)
    (splits / "train.txt").write_text(video + "\n")
    (splits / "val.txt").write_text("")
    return root


def test_fixture_reads_back(tmp_path: Path) -> None:
    root = write_video(tmp_path, [track_xml("pedestrian", "0_1_2b", [0, 1, 2]), track_xml("ped", "0_1_3", [4, 5])])
    video = jaad.read_video(root, "video_0001")
    assert video_problems(video, MANIFEST) == []
    beh, ped = video.tracks
    assert (beh.kind, ped.kind) == ("beh", "ped")
    assert beh.frames.tolist() == [0, 1, 2] and beh.boxes.tolist()[0] == [10, 10, 20, 30]
    assert beh.behaviour["cross"].tolist() == [1, 1, 1]
    assert beh.behaviour["action"].tolist() == [VOCAB["action"].index("walking")] * 3
    assert beh.attributes["crossing_point"] == 2 and VOCAB["signalized"][beh.attributes["signalized"]] == "NS"
    assert ped.behaviour == {} and ped.attributes == {}
    assert video.context["traffic_light"].tolist() == [VOCAB["traffic_light"].index("red")] * 10
    assert video.context["vehicle_action"].tolist() == [0] * 10
    assert jaad.read_splits(root) == {"video_0001": "train"}


def test_weather_cloud_means_cloudy(tmp_path: Path) -> None:
    video = jaad.read_video(write_video(tmp_path, [], weather="cloud"), "video_0001")
    assert VOCAB["weather"][video.scene["weather"]] == "cloudy"


def test_gaps_in_frames_and_unsorted_boxes(tmp_path: Path) -> None:
    root = write_video(tmp_path, [track_xml("pedestrian", "0_1_2b", [7, 0, 1, 4])])
    track = jaad.read_video(root, "video_0001").tracks[0]
    assert track.frames.tolist() == [0, 1, 4, 7]
    assert len(track.boxes) == len(track.occlusion) == len(track.behaviour["look"]) == 4


def test_ids_sharing_numbers_across_kinds(tmp_path: Path) -> None:
    tracks = [
        track_xml("ped", "0_1_2", [0, 1]),
        track_xml("pedestrian", "0_1_2b", [2, 3]),
        track_xml("people", "0_1_2p", [5]),
    ]
    video = jaad.read_video(write_video(tmp_path, tracks), "video_0001")
    assert [(t.track_id, t.kind) for t in video.tracks] == [("0_1_2", "ped"), ("0_1_2b", "beh"), ("0_1_2p", "people")]
    assert video.tracks[1].attributes and not video.tracks[0].attributes


def test_box_past_the_border_is_clipped_and_counted(tmp_path: Path) -> None:
    tracks = [
        track_xml("ped", "0_1_1", [0], box=(-5, 40, 30, 60)),  # past the left and bottom edges
        track_xml("ped", "0_1_2", [0, 1], box=(150, 10, 160, 20)),  # entirely right of a 100 px image
        track_xml("ped", "0_1_3", [0], box=(90, 0, 100, 50)),  # touches the border: not clipped
    ]
    video = jaad.read_video(write_video(tmp_path, tracks), "video_0001")
    assert video.clipped_boxes == 3
    assert [t.track_id for t in video.tracks] == ["0_1_1", "0_1_3"]
    assert video.tracks[0].boxes.tolist() == [[0, 40, 30, 50]]


def test_outside_boxes_are_skipped(tmp_path: Path) -> None:
    first = track_xml("ped", "0_1_1", [0, 1]).replace(' frame="1" keyframe="1" occluded="0" outside="0"',
                                                      ' frame="1" keyframe="1" occluded="0" outside="1"')
    tracks = [first, track_xml("ped", "0_1_2", [3], outside="1")]
    video = jaad.read_video(write_video(tmp_path, tracks), "video_0001")
    assert [(t.track_id, t.frames.tolist()) for t in video.tracks] == [("0_1_1", [0])]


def test_cross_irrelevant_is_minus_one_and_occluded_flag_fallback(tmp_path: Path) -> None:
    track = track_xml("pedestrian", "0_1_2b", [0], cross="irrelevant", occlusion=None)
    tracks = [track.replace('occluded="0"', 'occluded="1"')]
    track = jaad.read_video(write_video(tmp_path, tracks), "video_0001").tracks[0]
    assert track.behaviour["cross"].tolist() == [-1]
    assert track.occlusion.tolist() == [1]


def test_utf16_and_declared_encodings_are_read(tmp_path: Path) -> None:
    root = write_video(tmp_path, [track_xml("pedestrian", "0_1_2b", [0, 1])])
    expected = jaad.read_video(root, "video_0001")
    path = jaad.annotation_path(root, "annotations", "video_0001")
    path.write_bytes(path.read_text().encode("utf-16"))
    split = root / "split_ids" / "default" / "train.txt"
    split.write_bytes(b"\xef\xbb\xbfvideo_0001\r\n")
    video = jaad.read_video(root, "video_0001")
    assert video.tracks[0].boxes.tolist() == expected.tracks[0].boxes.tolist()
    assert jaad.read_splits(root) == {"video_0001": "train"}


# ---------------------------------------------------------------- bad input


def rejects(call: Any, path: Path, *needles: str) -> InputError:
    """`call()` must raise a one-line InputError naming `path` (and each needle)."""
    with pytest.raises(InputError) as caught:
        call()
    assert error_problems(caught.value, path) == []
    for needle in needles:
        assert needle in str(caught.value), str(caught.value)
    return caught.value


@pytest.fixture
def root(tmp_path: Path) -> Path:
    return write_video(tmp_path, [track_xml("pedestrian", "0_1_2b", [0, 1, 2]), track_xml("ped", "0_1_3", [3])])


def main_file(root: Path) -> Path:
    return jaad.annotation_path(root, "annotations", "video_0001")


def read(root: Path) -> Any:
    return lambda: jaad.read_video(root, "video_0001")


def edit(path: Path, old: str, new: str, count: int = 1) -> None:
    text = path.read_text()
    assert old in text, old
    path.write_text(text.replace(old, new, count))


@pytest.mark.parametrize(
    "mangle, needle",
    [
        (lambda b: b.replace(b"</track>", b"</trak>", 1), "malformed XML"),
        (lambda b: b[: len(b) // 2], "malformed XML"),
        (lambda b: b"", "malformed XML"),
        (lambda b: b"<annotations>" + b"\x00" + b"</annotations>", "malformed XML"),
        (lambda b: b'<?xml version="1.0" encoding="bogus"?>' + b, "unknown encoding"),
        (lambda b: b'<?xml version="1.0" encoding="utf-7"?>' + b, "multi-byte"),
        (lambda b: b.replace(b"annotations>", b"annotation>"), "root element"),
        (lambda b: BILLION_LAUGHS % b"annotations" + b.replace(b"<version>1.1", b"<version>&a9;"), "amplification"),
        (lambda b: EXTERNAL_ENTITY % b"annotations" + b.replace(b"<version>1.1", b"<version>&e;"), "undefined entity"),
    ],
    ids=["mismatched-tag", "truncated", "empty", "nul-byte", "unknown-encoding", "multibyte-encoding", "wrong-root",
         "entity-bomb", "external-entity"],
)  # fmt: skip
def test_unparseable_main_file(root: Path, mangle: Any, needle: str) -> None:
    path = main_file(root)
    path.write_bytes(mangle(path.read_bytes()))
    rejects(read(root), path, needle)


@pytest.mark.parametrize(
    "old, new, needle",
    [
        ('xtl="10"', 'xtl="nan"', "not a finite number"),
        ('ybr="30"', 'ybr="inf"', "not a finite number"),
        ('xbr="20"', 'xbr="twenty"', "not a number"),
        ('xtl="10"', 'xtl="25"', "negative size"),
        (' frame="1"', ' frame="1.5"', "not an integer"),
        (' frame="1"', ' frame="10"', "outside the video"),
        (' frame="1"', ' frame="-1"', "outside the video"),
        (' frame="1"', ' frame="0"', "two boxes for frame 0"),
        (' frame="1"', "", "frame is None"),
        (">walking<", ">running<", "action value 'running'"),
        ('<attribute name="action">walking</attribute>', "", "action value ''"),
        ("<weather>clear</weather>", "<weather>foggy</weather>", "weather value"),
        ('label="ped"', 'label="car"', "track label 'car'"),
        ('<attribute name="id">0_1_3</attribute>', '<attribute name="id">0_1_2b</attribute>', "occurs twice"),
        ('<attribute name="id">0_1_2b</attribute>', '<attribute name="id">0_1_9b</attribute>', "id changes"),
        ('<attribute name="id">0_1_2b</attribute>', '<attribute name="id"> </attribute>', "no id attribute"),
        (' frame="1" keyframe="1" occluded="0" outside="0"', ' frame="1" keyframe="1" occluded="0" outside="7"',
         "outside is '7', expected 0 or 1"),
        ("<size>10</size>", "<size>1000001</size>", "exceeds"),
        ("<size>10</size>", "<size>0</size>", "not positive"),
        ("<size>10</size>", "<size>nan</size>", "frame count"),
        ("<width>100</width>", "<width>1e12</width>", "not an integer"),
        ("<width>100</width>", "<width>1000000</width>", "exceeds"),
    ],
)  # fmt: skip
def test_bad_values_in_main_file(root: Path, old: str, new: str, needle: str) -> None:
    edit(main_file(root), old, new)
    rejects(read(root), main_file(root), needle)


def test_identifier_with_a_newline_gives_a_one_line_message(root: Path) -> None:
    edit(main_file(root), "0_1_2b", "0_1&#10;2b", count=-1)
    edit(main_file(root), ' frame="2"', ' frame="1"')
    error = rejects(read(root), main_file(root), r"'0_1\n2b'")
    assert "\n" not in str(error)


def test_huge_value_is_cut_in_the_message(root: Path) -> None:
    edit(main_file(root), ">walking<", f">{'x' * 100_000}<")
    assert len(str(rejects(read(root), main_file(root), "action value"))) < 500


@pytest.mark.parametrize(
    "kind, tag, needle",
    [("annotations", "meta", "no meta/task"), ("annotations", "annotations", "root element is <x>"),
     ("attributes", "ped_attributes", "root element is <x>"), ("traffic", "traffic_scene", "root element"),
     ("vehicle", "vehicle_info", "root element")],
)  # fmt: skip
def test_renamed_elements(root: Path, kind: str, tag: str, needle: str) -> None:
    path = jaad.annotation_path(root, kind, "video_0001")
    edit(path, f"<{tag}>", "<x>")
    edit(path, f"</{tag}>", "</x>")
    rejects(read(root), path, needle)


@pytest.mark.parametrize("kind", ["attributes", "traffic", "vehicle"])
def test_missing_side_file(root: Path, kind: str) -> None:
    path = jaad.annotation_path(root, kind, "video_0001")
    path.unlink()
    rejects(read(root), path, "missing")


@pytest.mark.parametrize("kind", ["attributes", "traffic", "vehicle"])
def test_side_file_that_is_a_directory_or_a_pipe(root: Path, kind: str) -> None:
    path = jaad.annotation_path(root, kind, "video_0001")
    path.unlink()
    path.mkdir()
    rejects(read(root), path, "not a regular file")
    path.rmdir()
    os.mkfifo(path)  # reading a FIFO would block forever
    rejects(read(root), path, "not a regular file")


@pytest.mark.parametrize(
    "kind, old, new, needle",
    [
        ("attributes", 'age="adult"', 'age="toddler"', "age value 'toddler'"),
        ("attributes", 'crossing="1"', 'crossing="2"', "crossing is 2"),
        ("attributes", 'crossing_point="2"', 'crossing_point="10"', "crossing_point is 10"),
        ("attributes", 'decision_point="-1"', 'decision_point="-132"', "decision_point is -132"),
        ("attributes", 'num_lanes="2"', 'num_lanes="-3"', "num_lanes is -3"),
        ("attributes", 'group_size="1"', 'group_size="nan"', "group_size"),
        ("attributes", 'id="0_1_2b"', 'id=""', "no id"),
        ("attributes", "<pedestrian ", '<pedestrian id="0_1_2b" /><pedestrian ', "occurs twice"),
        ("attributes", 'id="0_1_2b"', 'id="0_1_77b"', "pedestrian id '0_1_77b' is no track of"),
        ("traffic", 'ped_crossing="1"', 'ped_crossing="2"', "expected 0 or 1"),
        ("traffic", 'traffic_light="red"', 'traffic_light="blue"', "traffic_light value"),
        ("traffic", '<frame id="3"', '<frame id="11"', "outside the 10 frames"),
        ("traffic", '<frame id="3"', "<frame ", "frame id is None"),
        ("traffic", "<road_type>street</road_type>", "<road_type>highway</road_type>", "road_type value"),
        ("vehicle", 'action="stopped"', 'action="flying"', "vehicle_action value"),
        ("vehicle", 'id="0"', 'id="inf"', "not an integer"),
        ("vehicle", "</vehicle_info>", "", "malformed XML"),
    ],
)  # fmt: skip
def test_bad_side_files(root: Path, kind: str, old: str, new: str, needle: str) -> None:
    path = jaad.annotation_path(root, kind, "video_0001")
    edit(path, old, new)
    rejects(read(root), path, needle)


def test_size_too_small_for_a_side_file_names_both_files(root: Path) -> None:
    edit(main_file(root), "<size>10</size>", "<size>4</size>")
    traffic = jaad.annotation_path(root, "traffic", "video_0001")
    rejects(read(root), traffic, "frame 4 is outside the 4 frames", f"{main_file(root)} gives")
    attributes = jaad.annotation_path(root, "attributes", "video_0001")
    edit(attributes, 'crossing_point="2"', 'crossing_point="5"')
    rejects(read(root), attributes, "crossing_point is 5", f"{main_file(root)} gives")


def test_splits_bad_input(root: Path, tmp_path: Path) -> None:
    train = root / "split_ids" / "default" / "train.txt"
    train.write_text("video_0001\nvideo_0099\n")
    rejects(lambda: jaad.read_splits(root), train, "video_0099", "line 2", "is missing")
    train.write_text("video_0001\n")
    val = root / "split_ids" / "default" / "val.txt"
    val.write_text("video_0001\n")
    rejects(lambda: jaad.read_splits(root), val, "train.txt names too")
    val.unlink()
    val.mkdir()
    rejects(lambda: jaad.read_splits(root), val, "unreadable")
    shutil.rmtree(root / "split_ids")
    rejects(lambda: jaad.read_splits(root), root / "split_ids" / "default", "split folder")
    with pytest.raises(InputError, match="unknown split type"):
        jaad.read_splits(root, "all")


def test_missing_or_wrong_root(tmp_path: Path) -> None:
    rejects(lambda: jaad.list_videos(tmp_path / "nowhere"), tmp_path / "nowhere", "does not exist")
    rejects(lambda: jaad.read_video(tmp_path / "nowhere", "video_0001"), tmp_path / "nowhere", "missing")
    rejects(lambda: jaad.read_splits(tmp_path), tmp_path, "no annotations/ folder")


def test_missing_main_file(root: Path) -> None:
    main_file(root).unlink()
    rejects(read(root), main_file(root), "missing")
    assert jaad.list_videos(root) == []


def test_arrays_stay_aligned_after_clipping_and_sorting(tmp_path: Path) -> None:
    frames = [5, 3, 9, 0]
    track = track_xml("pedestrian", "0_1_2b", frames)
    track = track.replace(' frame="9" keyframe="1" occluded="0" outside="0" xtl="10"',
                          ' frame="9" keyframe="1" occluded="0" outside="0" xtl="-500"')
    track = track.replace(">looking<", ">not-looking<", 1)
    video = jaad.read_video(write_video(tmp_path, [track]), "video_0001")
    beh = video.tracks[0]
    assert beh.frames.tolist() == [0, 3, 5, 9]
    assert beh.behaviour["look"].tolist() == [1, 1, 0, 1]  # frame 5 came first in the file
    assert beh.boxes[:, 0].tolist() == [10, 10, 10, 0] and video.clipped_boxes == 1
    assert np.all(beh.boxes[:, 2] >= beh.boxes[:, 0])


def test_one_annotation_file_alone_has_the_tracks_and_an_unknown_context(jaad_root: Path, tmp_path: Path) -> None:
    full = jaad.read_video(jaad_root, "video_0012")
    alone = shutil.copyfile(jaad.annotation_path(jaad_root, "annotations", "video_0012"), tmp_path / "my_clip.xml")
    video = jaad.read_annotation_file(alone)
    assert (video.video_id, video.n_frames, video.width, video.height) == ("my_clip", full.n_frames, full.width,
                                                                            full.height)
    assert [t.track_id for t in video.tracks] == [t.track_id for t in full.tracks]
    for mine, theirs in zip(video.tracks, full.tracks):
        assert np.array_equal(mine.boxes, theirs.boxes) and np.array_equal(mine.frames, theirs.frames)
    assert set(video.context) == set(full.context)
    assert all(not values.any() for values in video.context.values())
    assert video.scene["road_type"] == -1
    with pytest.raises(InputError, match="missing"):
        jaad.read_annotation_file(tmp_path / "none.xml")
