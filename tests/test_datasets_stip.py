"""Tests of the STIP reader on the hand-written fixture of DATASETS.md section 4 and on bad input."""

from __future__ import annotations

import json
import os
import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest

from stipgraph.datasets import stip, stip_masks
from stipgraph.errors import InputError

SEQ = "town_1"
WIDTH, HEIGHT = 1936, 1216  # annotation space; the fixture video is 96x64


def _obj(match: str, box: tuple[float, float, float, float], crossed: bool, box_id: int, uid: str = "u") -> dict:
    x1, y1, x2, y2 = box
    return {"x1": x1, "y1": y1, "x2": x2, "y2": y2, "box": {"x1": x1, "y1": y1, "x2": x2, "y2": y2},
            "matchIds": match, "crossed": crossed, "boxId": box_id, "id": box_id, "UID": uid,
            "tags": ["pedestrian"], "type": "Rectangle", "width": WIDTH, "height": HEIGHT,
            "name": str(box_id), "locked": False}


def _box_a(frame: int) -> tuple[float, float, float, float]:
    return (100.0 + frame, 500.0, 180.0 + frame, 700.0)


def _box_b(frame: int) -> tuple[float, float, float, float]:
    return (1500.0, 480.0, 1560.0, 640.0)


def _write_json(path: Path, data: dict) -> None:
    path.write_text(json.dumps(data), encoding="utf-8")


def _write_fixture(root: Path) -> Path:
    folder = root / SEQ
    folder.mkdir(parents=True)
    (folder / f"{SEQ}.txt").write_text('00:01 -- 00:02 "intersection"\nno times on this line\n', encoding="utf-8")
    mapping = {i: round(i * 5 / 3) for i in range(41)}
    (folder / "mapping_idx00.pkl").write_bytes(pickle.dumps(mapping))
    # raw keys 1, 2, 3 -> 12 fps -1 (dropped), 5, 11 -> 20 fps 8, 18; a crosses at key 3 only
    raw = {
        "1": [_obj("a", _box_a(0), False, 1), _obj("b", _box_b(0), False, 2)],
        "2": [_obj("a", _box_a(8), False, 1), _obj("b", _box_b(8), False, 2), {"boxId": 3, "matchIds": "c"}],
        "3": [_obj("a", _box_a(18), True, 1), _obj("b", _box_b(18), False, 2)],
        "4": [],
    }
    _write_json(folder / f"{SEQ}_idx00.mkv.json", {"frames": raw})
    gt = {"8": raw["2"], "18": raw["3"]}
    _write_json(folder / f"new_{SEQ}_idx00.mkv.json", {"frames": gt})
    interpolated = {}
    for t in range(18):  # 0 .. last GT frame - 1, as the released postprocessor writes it
        if str(t) in gt:
            interpolated[str(t)] = gt[str(t)]
        else:
            interpolated[str(t)] = [_obj("a", _box_a(t), False, 1, "-1"), _obj("b", _box_b(t), False, 2, "-1")]
    _write_json(folder / f"processed_interpolations_new_{SEQ}_idx00.mkv.json",
                {"frames": interpolated, "framerate": "20", "inputTags": "pedestrian", "suggestiontype": "copy",
                 "scd": True, "tag_colors": ["#ffa20c"]})
    _write_json(folder / f"{SEQ}_idx98.mkv.json", {"frames": {"2": [_obj("s", (10.0, 20.0, 50.0, 120.0), False, 1)]}})
    _write_instances(folder)
    return folder


def _masks() -> dict[int, list[np.ndarray]]:
    person = np.zeros((64, 96), bool)
    person[10:40, 20:30] = True
    car = np.zeros((64, 96), bool)
    car[30:50, 50:90] = True
    zebra = np.zeros((64, 96), bool)
    zebra[55:60, :] = True
    light = np.zeros((64, 96), bool)
    light[0:6, 70:73] = True
    second_person = np.zeros((64, 96), bool)
    second_person[12:44, 60:66] = True
    return {4: [person, second_person], 31: [car], 8: [zebra], 24: [light]}


def _write_instances(folder: Path) -> None:
    target = folder / "instances" / f"{SEQ}_idx00.mkv" / "00:01--00:02"
    target.mkdir(parents=True)
    segm = np.empty(38, dtype=object)
    boxes = np.empty(38, dtype=object)
    for class_id in range(38):
        segm[class_id] = []
        boxes[class_id] = np.zeros((0, 4))
    for class_id, masks in _masks().items():
        for index, mask in enumerate(masks):
            rle = stip_masks.rle_encode(mask)
            if index == 0 and class_id in (4, 8):  # compressed text counts, as pycocotools writes them
                rle = {"size": rle["size"], "counts": stip_masks.rle_to_string(rle["counts"]).encode()}
            segm[class_id].append(rle)
        boxes[class_id] = np.array([[np.flatnonzero(m.any(0))[0], np.flatnonzero(m.any(1))[0],
                                     np.flatnonzero(m.any(0))[-1], np.flatnonzero(m.any(1))[-1]] for m in masks], float)
    np.save(target / "0000000021_segm.npy", segm, allow_pickle=True)
    np.save(target / "0000000021_box.npy", boxes, allow_pickle=True)


@pytest.fixture()
def root(tmp_path) -> Path:
    _write_fixture(tmp_path)
    return tmp_path


def test_raw_keys_map_to_20fps_with_key_1_dropped(root):
    video = stip.read_video(root, SEQ, source="raw")
    front = {t.track_id: t for t in video.tracks if t.kind == "beh"}
    assert set(front) == {"a", "b"}
    assert front["a"].frames.tolist() == [8, 18]
    assert front["a"].behaviour["cross"].tolist() == [0, 1]
    assert front["b"].behaviour["cross"].tolist() == [0, 0]
    assert np.allclose(front["a"].boxes[1], _box_a(18))
    assert stip.raw_key_to_frame(1, None) is None
    assert [stip.raw_key_to_frame(k, None) for k in (2, 3)] == [8, 18]


def test_gt_file_matches_the_mapped_raw_file(root):
    gt = stip.read_video(root, SEQ, source="gt")
    raw = stip.read_video(root, SEQ, source="raw")
    for a, b in zip(gt.tracks, raw.tracks):
        assert a.track_id == b.track_id and a.frames.tolist() == b.frames.tolist()
        assert np.array_equal(a.boxes, b.boxes)
        assert a.behaviour.keys() == b.behaviour.keys()
        assert all(np.array_equal(a.behaviour[k], b.behaviour[k]) for k in a.behaviour)


def test_interpolated_default_merges_the_last_gt_frame(root):
    video = stip.read_video(root, SEQ)
    track = next(t for t in video.tracks if t.track_id == "a")
    assert track.frames.tolist() == list(range(19))
    assert track.behaviour["cross"].tolist() == [0] * 18 + [1]
    assert video.context["annotated"].nonzero()[0].tolist() == [8, 18]
    assert video.fps == 20.0


def test_segments_and_frame_count(root):
    assert stip.read_segments(root, SEQ) == [(20, 40, "intersection")]
    video = stip.read_video(root, SEQ)
    assert video.n_frames == 41
    assert video.context["segment"][19] == 0 and video.context["segment"][20] == 1 and video.context["segment"][40] == 1


def test_image_size_comes_from_the_annotation_fields(root):
    writer = cv2.VideoWriter(str(root / SEQ / f"{SEQ}_idx00.mkv"), cv2.VideoWriter_fourcc(*"mp4v"), 20, (96, 64))
    for i in range(40):
        writer.write(np.full((64, 96, 3), i * 5, np.uint8))
    writer.release()
    video = stip.read_video(root, SEQ)
    assert (video.width, video.height) == (WIDTH, HEIGHT)
    capture = cv2.VideoCapture(str(stip.video_path(root, SEQ)))
    ok, frame = capture.read()
    assert ok and frame.shape[:2] == (64, 96)
    scale = frame.shape[1] / video.width
    assert scale == pytest.approx(96 / 1936)


def test_side_view_mapping_comes_from_configuration(root):
    default = stip.read_video(root, SEQ)
    side = [t for t in default.tracks if t.kind == "ped"]
    described = [(t.track_id, t.attributes["camera"], t.attributes["x_offset"]) for t in side]
    assert described == [("left:s", "left", -WIDTH)]
    assert side[0].frames.tolist() == [8]
    swapped = stip.read_video(root, SEQ, camera_views={"idx00": "front", "idx98": "right"})
    assert [(t.track_id, t.attributes["x_offset"]) for t in swapped.tracks if t.kind == "ped"] == [("right:s", WIDTH)]
    front_only = stip.read_video(root, SEQ, camera_views={"idx00": "front"})
    assert all(t.kind == "beh" for t in front_only.tracks)
    with pytest.raises(InputError, match="front camera"):
        stip.read_video(root, SEQ, camera_views={"idx98": "left"})


def test_instances_decode_per_class(root):
    assert stip_masks.instance_frames(root, SEQ) == [20]
    masks = stip_masks.read_instances(root, SEQ, 20)
    expected = _masks()
    assert sorted({c for c, _ in masks}) == [4, 8, 24, 31]
    for class_id, items in expected.items():
        got = [m for c, m in masks if c == class_id]
        assert len(got) == len(items)
        for a, b in zip(got, items):
            assert a.shape == (64, 96) and np.array_equal(a, b)
    assert [c for c, _ in stip_masks.read_instances(root, SEQ, 20, classes=[31, 24])] == [24, 31]
    boxes = dict(stip_masks.read_instance_boxes(root, SEQ, 20))
    assert boxes[31].tolist() == [[50, 30, 89, 49]]
    assert {stip_masks.class_group(c) for c in boxes} == {"pedestrian", "environment", "vehicle"}
    assert stip_masks.class_group(5) == "road_user" and stip_masks.class_group(0) is None
    with pytest.raises(InputError, match="no instance file"):
        stip_masks.read_instances(root, SEQ, 21)


def test_rle_round_trip_by_hand():
    mask = np.array([[0, 1, 1], [0, 1, 0]], bool)  # column-major: 0 0 1 1 1 0
    rle = stip_masks.rle_encode(mask)
    assert rle == {"size": [2, 3], "counts": [2, 3, 1]}
    assert np.array_equal(stip_masks.rle_decode(rle), mask)
    full = np.ones((2, 2), bool)
    assert stip_masks.rle_encode(full)["counts"] == [0, 4]
    counts = [5, 300, 2, 70000, 1, 0, 9]
    assert stip_masks.rle_from_string(stip_masks.rle_to_string(counts)) == counts
    with pytest.raises(ValueError, match="sum"):
        stip_masks.rle_decode({"size": [2, 3], "counts": [2, 3]})


def test_splits_use_the_paper_test_list_and_the_override(tmp_path):
    for seq in ("mountain-view-4", "sf_soma_2", "palo_alto_1", "downtown_ann_1-09-26-2017"):
        (tmp_path / seq).mkdir()
        _write_json(tmp_path / seq / f"new_{seq}_idx00.mkv.json", {"frames": {}})
    assert stip.read_splits(tmp_path) == {"mountain-view-4": "test", "sf_soma_2": "test", "palo_alto_1": "train",
                                          "downtown_ann_1-09-26-2017": "train"}
    assert "downtown_ann_1-09-26-2017" not in stip.read_splits(tmp_path, "all_views")
    _write_json(tmp_path / "splits.json", {"default": {"val": ["palo_alto_1"], "test": ["sf_soma_2"]}})
    assert stip.read_splits(tmp_path) == {"palo_alto_1": "val", "sf_soma_2": "test"}
    _write_json(tmp_path / "splits.json", {"default": {"test": ["nowhere"]}})
    with pytest.raises(InputError, match="nowhere"):
        stip.read_splits(tmp_path)
    with pytest.raises(InputError, match="unknown split type"):
        stip.read_splits(tmp_path, "random")


def test_boxes_outside_the_image_are_clipped_and_counted(root):
    path = root / SEQ / f"new_{SEQ}_idx00.mkv.json"
    data = json.loads(path.read_text())
    data["frames"]["8"][0]["box"] = {"x1": -20.0, "y1": 500.0, "x2": 2000.0, "y2": 700.0}
    data["frames"]["8"][1]["box"] = {"x1": 2000.0, "y1": 500.0, "x2": 2100.0, "y2": 700.0}
    _write_json(path, data)
    video = stip.read_video(root, SEQ, source="gt")
    a = next(t for t in video.tracks if t.track_id == "a")
    b = next(t for t in video.tracks if t.track_id == "b")
    assert a.boxes[0].tolist() == [0.0, 500.0, WIDTH, 700.0]
    assert b.frames.tolist() == [18]
    assert video.clipped_boxes == 2


def _corrupt(root: Path, source: str, edit) -> None:
    name = {"gt": f"new_{SEQ}_idx00.mkv.json"}[source]
    path = root / SEQ / name
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data), encoding="utf-8")


@pytest.mark.parametrize("edit, message", [
    (lambda d: d["frames"]["8"][0]["box"].update(x1="abc"), "x1 is 'abc', not a number"),
    (lambda d: d["frames"]["8"][0]["box"].update(x2=float("nan")), "not a finite number"),
    (lambda d: d["frames"]["8"][0]["box"].update(y2=1e12), "not a finite number"),
    (lambda d: d["frames"]["8"][0]["box"].update(x2=1.0), "negative size"),
    (lambda d: d["frames"]["8"][0].pop("matchIds"), "matchIds is None"),
    (lambda d: d["frames"]["8"][0].update(crossed="yes"), "crossed is 'yes'"),
    (lambda d: d["frames"]["8"][0].update(box=[1, 2, 3, 4]), "box is list"),
    (lambda d: d["frames"].update({"8": {"a": 1}}), "not a list of objects"),
    (lambda d: d["frames"].update({"x9": []}), "frame key 'x9' is not an integer"),
    (lambda d: d["frames"]["8"].append(d["frames"]["8"][0]), "two boxes for frame 8"),
    (lambda d: d.pop("frames"), "no 'frames' object"),
    (lambda d: d["frames"].update({"08": d["frames"]["8"]}), "frame 8: frame key '08' repeats frame 8"),
    (lambda d: d["frames"].update({" 18": []}), "frame 18: frame key ' 18' repeats frame 18"),
])
def test_bad_annotation_json_names_file_and_record(root, edit, message):
    _corrupt(root, "gt", edit)
    with pytest.raises(InputError, match=message) as error:
        stip.read_video(root, SEQ, source="gt")
    assert f"new_{SEQ}_idx00.mkv.json" in str(error.value)


def test_truncated_json_and_missing_files(root):
    path = root / SEQ / f"new_{SEQ}_idx00.mkv.json"
    path.write_text(path.read_text()[:40], encoding="utf-8")
    with pytest.raises(InputError, match="malformed JSON") as error:
        stip.read_video(root, SEQ, source="gt")
    assert str(path) in str(error.value)
    with pytest.raises(InputError, match="no front-camera annotation"):
        stip.read_video(root, "elsewhere")
    with pytest.raises(InputError, match="does not exist"):
        stip.list_videos(root / "missing")


def test_bad_segments_line(root):
    (root / SEQ / f"{SEQ}.txt").write_text('00:01 -- 0x:02 "oops"\n', encoding="utf-8")
    with pytest.raises(InputError, match="line 1"):
        stip.read_segments(root, SEQ)


def test_a_mapping_key_that_is_a_digit_but_not_a_number_is_one_line(root):
    (root / SEQ / "mapping_idx00.pkl").write_bytes(pickle.dumps({"\u00b2": 3, 1: 2}))
    with pytest.raises(InputError, match="is not a pair of frame indices"):
        stip.read_video(root, SEQ, source="raw")


def test_unsafe_or_corrupt_pickles_are_refused(root):
    class Exploit:
        def __reduce__(self):
            return (os.getcwd, ())

    (root / SEQ / "mapping_idx00.pkl").write_bytes(pickle.dumps(Exploit()))
    with pytest.raises(InputError, match="refusing to load"):
        stip.read_video(root, SEQ, source="raw")
    (root / SEQ / "mapping_idx00.pkl").write_bytes(b"\x80\x04garbage")
    with pytest.raises(InputError, match="unreadable pickle"):
        stip.read_video(root, SEQ, source="raw")
    segm = next((root / SEQ / "instances").rglob("*_segm.npy"))
    np.save(segm, np.empty(5, dtype=object), allow_pickle=True)
    with pytest.raises(InputError, match="one entry per class"):
        stip_masks.read_instances(root, SEQ, 20)
    bad = np.empty(38, dtype=object)
    for i in range(38):
        bad[i] = []
    bad[4] = [{"size": [64, 96], "counts": [1, 2]}]
    np.save(segm, bad, allow_pickle=True)
    with pytest.raises(InputError, match="class 4 instance 0"):
        stip_masks.read_instances(root, SEQ, 20)


def test_error_in_a_merged_gt_frame_names_the_gt_file(root):
    _corrupt(root, "gt", lambda d: d["frames"]["18"][0].update(box=True))
    with pytest.raises(InputError, match="box is bool") as error:
        stip.read_video(root, SEQ)
    assert f"new_{SEQ}_idx00.mkv.json" in str(error.value)


def test_corrupt_npy_header_huge_frame_key_and_huge_mask(root):
    segm = next((root / SEQ / "instances").rglob("*_segm.npy"))
    data = segm.read_bytes()
    segm.write_bytes(data.replace(b",)", b", ", 1))
    with pytest.raises(InputError, match="unreadable .npy file") as error:
        stip_masks.read_instances(root, SEQ, 20)
    assert str(segm) in str(error.value)
    bad = np.empty(38, dtype=object)
    for i in range(38):
        bad[i] = []
    bad[8] = [{"size": [10**6, 10**6], "counts": [10**12]}]
    np.save(segm, bad, allow_pickle=True)
    with pytest.raises(InputError, match="too large"):
        stip_masks.read_instances(root, SEQ, 20)
    _corrupt(root, "gt", lambda d: d["frames"].update({"999999999": []}))
    with pytest.raises(InputError, match="outside 0..999999"):
        stip.read_video(root, SEQ, source="gt")


@pytest.mark.parametrize("name, source, old, new, message", [
    (f"new_{SEQ}_idx00.mkv.json", "gt", '{"frames": {', '{"frames": {"18": [], ', "frame 18: frame key '18' occurs twice"),
    (f"processed_interpolations_new_{SEQ}_idx00.mkv.json", None, '{"frames": {', '{"frames": {"3": [], ',
     "frame 3: frame key '3' occurs twice"),
    (f"{SEQ}_idx00.mkv.json", "raw", '{"frames": {', '{"frames": {"2": [], ', "frame 2: frame key '2' occurs twice"),
    (f"new_{SEQ}_idx00.mkv.json", "gt", '"box": {"x1": 108.0', '"box": {"x1": 5.0, "x1": 108.0',
     "key 'x1' occurs twice in one object"),
])
def test_a_key_written_twice_is_refused(root, name, source, old, new, message):
    path = root / SEQ / name
    text = path.read_text(encoding="utf-8")
    assert old in text
    path.write_text(text.replace(old, new, 1), encoding="utf-8")
    with pytest.raises(InputError, match=message) as error:
        stip.read_video(root, SEQ, source=source)
    assert str(path) in str(error.value)


@pytest.mark.parametrize("table, message", [
    ({"default": {"train": ["palo_alto_1"], "test": ["palo_alto_1"]}},
     "default/test: sequence 'palo_alto_1' is already in split 'train'"),
    ({"default": {"train": ["palo_alto_1", "palo_alto_1"]}}, "default/train: sequence 'palo_alto_1' is already in"),
    ({"default": {"test": ["nowhere"]}}, "default/test: names sequence 'nowhere'"),
])
def test_bad_split_override_names_the_split(tmp_path, table, message):
    (tmp_path / "palo_alto_1").mkdir()
    _write_json(tmp_path / "palo_alto_1" / "new_palo_alto_1_idx00.mkv.json", {"frames": {}})
    _write_json(tmp_path / "splits.json", table)
    with pytest.raises(InputError, match=message) as error:
        stip.read_splits(tmp_path)
    assert str(tmp_path / "splits.json") in str(error.value)


def test_split_override_with_a_split_type_written_twice(tmp_path):
    (tmp_path / "palo_alto_1").mkdir()
    _write_json(tmp_path / "palo_alto_1" / "new_palo_alto_1_idx00.mkv.json", {"frames": {}})
    (tmp_path / "splits.json").write_text('{"default": {}, "default": {"test": ["palo_alto_1"]}}', encoding="utf-8")
    with pytest.raises(InputError, match="key 'default' occurs twice"):
        stip.read_splits(tmp_path)
