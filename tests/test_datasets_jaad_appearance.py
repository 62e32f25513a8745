"""Tests of the JAAD appearance reader: the real files against an independent ElementTree parse joined by
(label, old_id), the fast path against the careful one, and each kind of bad or missing input."""

from __future__ import annotations

import shutil
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from support.oracles import error_problems
from test_datasets_jaad import track_xml, write_video

from stipgraph.cache.schema import APPEARANCE_FIELDS, ORIENTATION_FIELDS
from stipgraph.datasets import jaad, jaad_appearance
from stipgraph.errors import InputError

FLAGS = ORIENTATION_FIELDS + APPEARANCE_FIELDS


def test_flag_names_are_those_of_the_real_files(jaad_root: Path) -> None:
    box = ET.parse(jaad_appearance.appearance_path(jaad_root, "video_0001")).getroot().find("track/box")
    assert sorted(box.attrib) == sorted((*FLAGS, "frame")) and len(FLAGS) == 24


@pytest.fixture(scope="module")
def real_videos(jaad_root: Path) -> dict[str, Any]:
    return {video_id: jaad.read_video(jaad_root, video_id) for video_id in jaad.list_videos(jaad_root)}


@pytest.mark.slow
def test_real_files_join_by_old_id_and_cover_every_box(jaad_root: Path, real_videos: dict[str, Any]) -> None:
    labels = {"pedestrian": "beh", "ped": "ped"}
    boxes = {"beh": 0, "ped": 0, "people": 0}
    known = dict(boxes)
    id_mismatches = 0
    for video_id, video in real_videos.items():
        root = ET.parse(jaad_appearance.appearance_path(jaad_root, video_id)).getroot()
        expected = {}
        for track in root.findall("track"):
            rows = {int(box.get("frame")): [int(box.get(name)) for name in FLAGS] for box in track.findall("box")}
            expected[(labels[track.get("label")], track.get("old_id"))] = (track.get("id"), rows)
        for track in video.tracks:
            boxes[track.kind] += track.n_frames
            if track.kind == "people":
                assert track.appearance == {}
                continue
            file_id, rows = expected[(track.kind, track.old_id)]
            id_mismatches += file_id != track.track_id
            values = np.stack([track.appearance[name] for name in FLAGS], axis=1)
            assert values.dtype == np.int8 and values.shape == (track.n_frames, 24)
            assert values.tolist() == [rows[int(frame)] for frame in track.frames], (video_id, track.track_id)
            known[track.kind] += int((values >= 0).all(axis=1).sum())
    assert boxes == {"beh": 71388, "ped": 144076, "people": 7200}
    assert known == {"beh": 71388, "ped": 144076, "people": 0}
    assert id_mismatches > 0  # the quirk is real: joining by id would have mislabelled these


def test_fast_and_careful_paths_agree_on_real_and_reformatted_files(jaad_root: Path, tmp_path: Path) -> None:
    for video_id in ("video_0001", "video_0073", "video_0263"):
        path = jaad_appearance.appearance_path(jaad_root, video_id)
        data = path.read_bytes()
        fast = jaad_appearance._fast_tracks(data)
        assert fast is not None
        careful = jaad_appearance._tree_tracks(path)
        pretty = tmp_path / f"{video_id}.xml"
        tree = ET.ElementTree(ET.fromstring(data))
        ET.indent(tree)
        tree.write(pretty, encoding="utf-8", xml_declaration=True)
        assert jaad_appearance._fast_tracks(pretty.read_bytes()) is None  # reformatted: the careful path reads it
        for one, two, three in zip(fast, careful, jaad_appearance._tree_tracks(pretty), strict=True):
            assert one[:3] == two[:3] == three[:3]
            for a, b, c in zip(one[3:], two[3:], three[3:]):
                assert a.dtype == b.dtype == c.dtype and np.array_equal(a, b) and np.array_equal(a, c)


# ---------------------------------------------------------------- hand-made fixtures


def box(frame: int, pose: str = "front", **flags: str) -> str:
    values = {name: "0" for name in FLAGS}
    values.update({f"pose_{pose}": "1", **flags, "frame": str(frame)})
    return "<box " + " ".join(f'{name}="{values[name]}"' for name in sorted(values)) + " />"


def appearance_track(track_id: str, label: str, old_id: str, boxes: list[str]) -> str:
    return f'<track id="{track_id}" label="{label}" old_id="{old_id}">{"".join(boxes)}</track>'


@pytest.fixture
def root(tmp_path: Path) -> Path:
    """One video: a behaviour track (frames 0-2), a bystander (3-4) and a group box (5)."""
    return write_video(tmp_path, [track_xml("pedestrian", "0_1_2b", [0, 1, 2], old_id="pedestrian1"),
                                  track_xml("ped", "0_1_3", [3, 4], old_id="ped1"),
                                  track_xml("people", "0_1_4p", [5], old_id="people1")])


def write_appearance(root: Path, *tracks: str, text: str | None = None) -> Path:
    path = jaad_appearance.appearance_path(root, "video_0001")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text if text is not None else f"<pedestrian_appearance>{''.join(tracks)}</pedestrian_appearance>")
    return path


def good_tracks() -> list[str]:
    return [appearance_track("0_1_2b", "pedestrian", "pedestrian1", [box(2, "left"), box(0, "left", cap="1"),
                                                                      box(1, "back")]),
            appearance_track("0_1_9", "ped", "ped1", [box(3, "right"), box(4, "right"), box(7)])]


def flags_of(video: Any, index: int, names: tuple[str, ...] = FLAGS) -> list[list[int]]:
    return np.stack([video.tracks[index].appearance[name] for name in names], axis=1).tolist()


def test_boxes_join_by_label_and_old_id_and_sort_by_frame(root: Path) -> None:
    write_appearance(root, *good_tracks())
    video = jaad.read_video(root, "video_0001")
    assert flags_of(video, 0, ORIENTATION_FIELDS) == [[0, 0, 1, 0], [0, 1, 0, 0], [0, 0, 1, 0]]
    assert video.tracks[0].appearance["cap"].tolist() == [1, 0, 0]
    assert flags_of(video, 1, ORIENTATION_FIELDS) == [[0, 0, 0, 1], [0, 0, 0, 1]]  # id 0_1_9 is not the main id
    assert video.tracks[2].appearance == {}  # group boxes have no appearance: unknown


def test_a_box_without_appearance_is_unknown_not_zero(root: Path) -> None:
    write_appearance(root, appearance_track("0_1_2b", "pedestrian", "pedestrian1", [box(0), box(2)]))
    video = jaad.read_video(root, "video_0001")
    rows = flags_of(video, 0)
    assert rows[1] == [-1] * 24 and rows[0][0] == 1 and min(rows[0]) == 0
    assert video.tracks[1].appearance == {}  # no appearance track at all


@pytest.mark.parametrize("text", ["", "  \n", "<pedestrian_appearance />", "<?xml version='1.0'?>\n<pedestrian_appearance/>"])
def test_an_empty_file_leaves_every_track_unknown(root: Path, text: str) -> None:
    write_appearance(root, text=text)
    assert all(track.appearance == {} for track in jaad.read_video(root, "video_0001").tracks)


def test_a_missing_file_or_folder_leaves_every_track_unknown(root: Path) -> None:
    assert jaad.appearance_groups(root) == ()
    assert all(track.appearance == {} for track in jaad.read_video(root, "video_0001").tracks)
    (root / "annotations_appearance").mkdir()
    assert jaad.appearance_groups(root) == ("orientation", "appearance")
    assert jaad.missing_appearance(root, ["video_0001"]) == ["video_0001"]
    assert all(track.appearance == {} for track in jaad.read_video(root, "video_0001").tracks)


def rejects(root: Path, path: Path, *needles: str) -> None:
    with pytest.raises(InputError) as caught:
        jaad.read_video(root, "video_0001")
    assert error_problems(caught.value, path) == []
    for needle in needles:
        assert needle in str(caught.value), str(caught.value)


@pytest.mark.parametrize(
    "old, new, needles",
    [
        ('cap="0"', 'cap="2"', ("track 0_1_2b frame 2", "cap is '2', expected 0 or 1")),
        ('cap="0"', 'cap=""', ("cap is '', expected 0 or 1",)),
        ('cap="0" ', "", ("box has no cap flag",)),
        ('frame="1"', 'frame="one"', ("frame is 'one', not a frame number",)),
        ('frame="1"', 'frame="2"', ("two boxes for frame 2",)),
        ('label="ped"', 'label="cyclist"', ("track label 'cyclist' is not one of",)),
        ('old_id="ped1"', 'old_id=""', ("track has no old_id",)),
        ('old_id="ped1"', 'old_id="ped7"', ("track 0_1_9", "label ped old_id 'ped7' matches no track of")),
        ('old_id="ped1"', 'old_id="pedestrian1"', ("matches no track",)),
        ("</track>", "</trak>", ("malformed XML",)),
        ("<pedestrian_appearance>", "<appearance>", ("malformed XML",)),
    ],
    ids=["flag-2", "flag-empty", "flag-missing", "frame-text", "frame-twice", "label", "no-old-id", "no-match",
         "wrong-kind", "mismatched-tag", "wrong-root"],
)  # fmt: skip
def test_bad_records_are_one_line_naming_file_and_record(root: Path, old: str, new: str,
                                                         needles: tuple[str, ...]) -> None:
    path = write_appearance(root, *good_tracks())
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))
    rejects(root, path, *needles)


def test_a_track_given_twice_and_a_wrong_root_element(root: Path) -> None:
    path = write_appearance(root, *good_tracks(), good_tracks()[1])
    rejects(root, path, "label ped old_id 'ped1' occurs in two tracks")
    path = write_appearance(root, text="<appearance><track/></appearance>")
    rejects(root, path, "root element is <'appearance'>, expected <pedestrian_appearance>")


def test_a_track_the_reader_left_out_is_no_error(root: Path) -> None:
    """A main-file track whose every box lies outside the image is not read; its appearance is skipped."""
    main = jaad.annotation_path(root, "annotations", "video_0001")
    text = main.read_text().replace("</annotations>", track_xml("ped", "0_1_5", [6], old_id="ped2", outside="1")
                                    + "</annotations>")
    main.write_text(text)
    write_appearance(root, *good_tracks(), appearance_track("0_1_5", "ped", "ped2", [box(6)]))
    video = jaad.read_video(root, "video_0001")
    assert [track.track_id for track in video.tracks] == ["0_1_2b", "0_1_3", "0_1_4p"]


def test_a_directory_in_place_of_the_file(root: Path) -> None:
    path = jaad_appearance.appearance_path(root, "video_0001")
    path.mkdir(parents=True)
    rejects(root, path, "appearance path is not a regular file")
    shutil.rmtree(path)
