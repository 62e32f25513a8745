"""Tests of the PIE reader on the hand-written fixture of DATASETS.md section 4 and on bad input."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from stipgraph.datasets import pie
from stipgraph.errors import InputError

N = 60
OBD_FIELDS = ("GPS_speed", "OBD_speed", "heading_angle", "latitude", "longitude", "pitch", "roll", "yaw",
              "accX", "accY", "accZ", "gyroX", "gyroY", "gyroZ")


def _annotations(n_frames: int = N) -> ET.Element:
    root = ET.Element("annotations")
    ET.SubElement(root, "version").text = "1.1"
    task = ET.SubElement(ET.SubElement(root, "meta"), "task")
    ET.SubElement(task, "size").text = str(n_frames)
    size = ET.SubElement(task, "original_size")
    ET.SubElement(size, "width").text = "1920"
    ET.SubElement(size, "height").text = "1080"
    return root


def _track(root: ET.Element, label: str, track_id: str, frames, attributes=lambda t: {},
           box=lambda t: (100, 200, 150, 320), outside=(), occluded=lambda t: 0) -> ET.Element:
    track = ET.SubElement(root, "track", {"label": label})
    for t in frames:
        x1, y1, x2, y2 = box(t)
        element = ET.SubElement(track, "box", {
            "frame": str(t), "keyframe": "1", "occluded": str(occluded(t)), "outside": "1" if t in outside else "0",
            "xtl": f"{x1:.2f}", "ytl": f"{y1:.2f}", "xbr": f"{x2:.2f}", "ybr": f"{y2:.2f}"})
        ET.SubElement(element, "attribute", {"name": "id"}).text = track_id
        for name, value in attributes(t).items():
            ET.SubElement(element, "attribute", {"name": name}).text = value
    return track


def _pedestrian_attributes(t: int) -> dict[str, str]:
    return {
        "occlusion": ("none", "part", "full")[t % 3],
        "action": "walking" if t >= 20 else "standing",
        "gesture": {3: "hand_ack", 4: "hand_yield", 5: "hand_rightofway", 6: "nod", 7: "other"}.get(t, "__undefined__"),
        "look": "looking" if t % 10 == 0 else "not-looking",
        "cross": "crossing" if t >= 40 else "not-crossing",
    }


def _write(path: Path, element: ET.Element) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(ET.tostring(element))


def _write_video(root: Path, set_id: str, video: str, set_number: int, full: bool) -> None:
    annotations = _annotations()
    prefix = f"{set_number}_{int(video[-4:])}"
    _track(annotations, "pedestrian", f"{prefix}_1", range(N), _pedestrian_attributes, outside={59})
    attributes = ET.Element("ped_attributes")
    ET.SubElement(attributes, "pedestrian", {
        "id": f"{prefix}_1", "age": "adult", "gender": "female", "crossing": "1", "intention_prob": "0.8",
        "exp_start_point": "5", "critical_point": "30", "crossing_point": "40", "intersection": "four-way",
        "signalized": "CS", "traffic_direction": "TW", "num_lanes": "2"})
    if full:
        _track(annotations, "vehicle", f"{prefix}_2v", range(0, 30), lambda t: {"type": "car"},
               box=lambda t: (600, 500, 900, 700))
        _track(annotations, "traffic_light", f"{prefix}_3tl", range(N),
               lambda t: {"type": "regular", "state": "red" if t < 30 else "green"},
               box=lambda t: (1000, 100, 1020, 150))
        _track(annotations, "traffic_light", f"{prefix}_7tl", range(N),
               lambda t: {"type": "pedestrian", "state": "yellow"}, box=lambda t: (1200, 300, 1300, 500))
        _track(annotations, "sign", f"{prefix}_4s", range(10, 40), lambda t: {"type": "ped_blue"},
               box=lambda t: (1500, 200, 1540, 240))
        _track(annotations, "crosswalk", f"{prefix}_5c", range(0, 50), box=lambda t: (300, 800, 1600, 900))
        _track(annotations, "transit_station", f"{prefix}_6ts", range(0, 20), box=lambda t: (1700, 300, 1900, 600),
               occluded=lambda t: int(t > 10))
        obd = ET.Element("vehicle_info")
        for t in range(N):
            values = {name: f"{0.1 * i:.2f}" for i, name in enumerate(OBD_FIELDS)}
            values["OBD_speed"] = "0.0" if t < 20 else f"{min(30.0, (t - 20) * 2.0):.1f}"
            ET.SubElement(obd, "frame", {"id": str(t), **values})
        _write(root / "annotations_vehicle" / set_id / f"{video}_obd.xml", obd)
    _write(root / "annotations" / set_id / f"{video}_annt.xml", annotations)
    _write(root / "annotations_attributes" / set_id / f"{video}_attributes.xml", attributes)


@pytest.fixture()
def root(tmp_path) -> Path:
    _write_video(tmp_path, "set01", "video_0001", 1, full=True)
    _write_video(tmp_path, "set03", "video_0001", 3, full=False)
    _write_video(tmp_path, "set05", "video_0001", 5, full=False)
    return tmp_path


def test_videos_and_splits_by_set(root):
    assert pie.list_videos(root) == ["set01_video_0001", "set03_video_0001", "set05_video_0001"]
    assert pie.read_splits(root) == {"set01_video_0001": "train", "set03_video_0001": "test", "set05_video_0001": "val"}
    assert pie.split_video_id("set01_video_0001") == ("set01", "video_0001")


def test_outside_box_excluded_and_behaviour_mapped(root):
    video = pie.read_video(root, "set01_video_0001")
    (track,) = video.tracks
    assert track.track_id == "1_1_1" and track.kind == "beh"
    assert track.frames.tolist() == list(range(59))
    words = pie._manifest()["vocabularies"]
    assert track.behaviour["cross"].tolist() == [0] * 40 + [1] * 19
    assert track.behaviour["action"][19:21].tolist() == [0, 1]
    assert track.behaviour["hand_gesture"][3:8].tolist() == [1, 2, 3, 4, 5]
    assert track.behaviour["nod"][6] == 1 and track.behaviour["nod"].sum() == 1
    assert track.behaviour["look"][[0, 1, 10]].tolist() == [1, 0, 1]
    assert track.occlusion[:3].tolist() == [0, 1, 2]
    assert words["hand_gesture"][int(track.behaviour["hand_gesture"][4])] == "hand_yield"
    assert np.allclose(track.boxes[0], [100, 200, 150, 320])


def test_attributes_and_intention_window(root):
    video = pie.read_video(root, "set01_video_0001")
    (track,) = video.tracks
    assert track.attributes["crossing"] == 1
    assert track.attributes["intention_prob"] == pytest.approx(0.8)
    points = ("exp_start_point", "critical_point", "crossing_point")
    assert tuple(track.attributes[name] for name in points) == (5, 30, 40)
    window = pie.intention_window(track)
    assert len(window) == 26 and window[0] == 5 and window[-1] == 30


def test_objects_and_derived_flags(root):
    video = pie.read_video(root, "set01_video_0001")
    kinds = {o.track_id: o.kind for o in video.objects}
    assert kinds == {"1_1_2v": "vehicle", "1_1_3tl": "traffic_light", "1_1_7tl": "traffic_light", "1_1_4s": "sign",
                     "1_1_5c": "crosswalk", "1_1_6ts": "transit_station"}
    objects = {o.track_id: o for o in video.objects}
    assert objects["1_1_2v"].attributes == {"type": 0}
    assert objects["1_1_4s"].attributes == {"type": 0}
    assert objects["1_1_5c"].attributes == {}
    assert objects["1_1_6ts"].occlusion.tolist() == [0] * 11 + [1] * 9
    assert objects["1_1_3tl"].behaviour["state"].tolist() == [1] * 30 + [3] * 30
    context = video.context
    assert context["ped_sign"].nonzero()[0].tolist() == list(range(10, 40))
    assert context["stop_sign"].sum() == 0
    assert context["ped_crossing"].nonzero()[0].tolist() == list(range(50))
    assert context["traffic_light"].tolist() == [1] * 30 + [2] * 30  # the regular light wins over the bigger one
    assert video.clipped_boxes == 0


def test_obd_signals_and_vehicle_action(root):
    video = pie.read_video(root, "set01_video_0001")
    context = video.context
    assert context["vehicle_known"].all()
    assert context["obd_speed"][30] == pytest.approx(20.0)
    assert context["acc_x"][0] == pytest.approx(0.8) and context["gyro_z"][0] == pytest.approx(1.3)
    words = pie._manifest()["vocabularies"]["vehicle_action"]
    actions = [words[a] for a in context["vehicle_action"]]
    assert actions[0] == "stopped" and actions[30] == "accelerating" and actions[-1] == "moving_fast"
    other = pie.read_video(root, "set03_video_0001")
    assert not other.context["vehicle_known"].any() and other.objects == []
    assert other.context["traffic_light"].sum() == 0


def test_boxes_outside_the_image_are_clipped_and_counted(tmp_path):
    annotations = _annotations(10)
    _track(annotations, "pedestrian", "1_1_1", range(10), _pedestrian_attributes,
           box=lambda t: (-10, 200, 1950, 320) if t == 2 else (2000, 10, 2100, 50) if t == 3 else (10, 20, 30, 40))
    _write(tmp_path / "annotations" / "set01" / "video_0001_annt.xml", annotations)
    _write(tmp_path / "annotations_attributes" / "set01" / "video_0001_attributes.xml", ET.Element("ped_attributes"))
    video = pie.read_video(tmp_path, "set01_video_0001")
    (track,) = video.tracks
    assert video.clipped_boxes == 2
    assert 3 not in track.frames.tolist()
    assert track.boxes[2].tolist() == [0.0, 200.0, 1920.0, 320.0]
    assert track.attributes == {}


def _replace(path: Path, old: str, new: str, count: int = 1) -> None:
    text = path.read_text(encoding="utf-8")
    assert old in text
    path.write_text(text.replace(old, new, count), encoding="utf-8")


ANNT = Path("annotations/set01/video_0001_annt.xml")


@pytest.mark.parametrize("old, new, message", [
    ('xtl="100.00"', 'xtl="nan"', "xtl is 'nan', not a finite number"),
    ('xbr="150.00"', 'xbr="inf"', "not a finite number"),
    ('ybr="320.00"', 'ybr="1e12"', "not a finite number"),
    ('xtl="100.00"', 'xtl="left"', "xtl is 'left', not a number"),
    (' frame="0"', ' frame="1.5"', "not an integer"),
    (' frame="0"', ' frame="600"', "outside the video's 60 frames"),
    (' frame="1"', ' frame="0"', "two boxes for frame 0"),
    ('label="vehicle"', 'label="tree"', "track label 'tree'"),
    (">red<", ">purple<", "traffic_light_state value 'purple'"),
    (">car<", ">spaceship<", "vehicle_type value 'spaceship'"),
    (">walking<", ">running<", "action value 'running'"),
    ('outside="0"', 'outside="maybe"', "outside is 'maybe'"),
    ("<size>60</size>", "<size>sixty</size>", "frame count is 'sixty'"),
    ('xtl="100.00"', 'xtl="1_0_0"', "xtl is '1_0_0', not a number"),
    (' frame="10"', ' frame="1_0"', "frame is '1_0', not a number"),
])
def test_bad_annotation_xml_names_file_and_record(root, old, new, message):
    _replace(root / ANNT, old, new)
    with pytest.raises(InputError, match=message) as error:
        pie.read_video(root, "set01_video_0001")
    assert str(root / ANNT) in str(error.value)


def test_truncated_xml_and_missing_files(root):
    path = root / ANNT
    path.write_text(path.read_text()[:200], encoding="utf-8")
    with pytest.raises(InputError, match="malformed XML") as error:
        pie.read_video(root, "set01_video_0001")
    assert str(path) in str(error.value)
    (root / "annotations_attributes" / "set03" / "video_0001_attributes.xml").unlink()
    with pytest.raises(InputError, match="annotation file is missing"):
        pie.read_video(root, "set03_video_0001")
    with pytest.raises(InputError, match="not of the form"):
        pie.read_video(root, "video_0001")
    with pytest.raises(InputError, match="no annotations/ folder"):
        pie.list_videos(root / "annotations_vehicle")


def test_bad_attribute_and_obd_values(root):
    attributes = root / "annotations_attributes" / "set01" / "video_0001_attributes.xml"
    _replace(attributes, 'intention_prob="0.8"', 'intention_prob="NaN"')
    with pytest.raises(InputError, match="pedestrian 1_1_1: intention_prob") as error:
        pie.read_video(root, "set01_video_0001")
    assert str(attributes) in str(error.value)
    _replace(attributes, 'intention_prob="NaN"', 'intention_prob="0.8"')
    obd = root / "annotations_vehicle" / "set01" / "video_0001_obd.xml"
    _replace(obd, 'OBD_speed="0.0"', 'OBD_speed="fast"')
    with pytest.raises(InputError, match="frame 0: OBD_speed is 'fast'"):
        pie.read_video(root, "set01_video_0001")


def test_unknown_encoding_and_out_of_range_attributes(root):
    path = root / ANNT
    path.write_bytes(b'<?xml version="1.0" encoding="bogus"?>' + path.read_bytes())
    with pytest.raises(InputError, match="unreadable XML") as error:
        pie.read_video(root, "set01_video_0001")
    assert str(path) in str(error.value)
    attributes = root / "annotations_attributes" / "set03" / "video_0001_attributes.xml"
    _replace(attributes, 'critical_point="30"', 'critical_point="-116"')
    with pytest.raises(InputError, match="critical_point is -116, not -1 or a frame"):
        pie.read_video(root, "set03_video_0001")
    _replace(attributes, 'critical_point="-116"', 'critical_point="30"')
    _replace(attributes, 'intention_prob="0.8"', 'intention_prob="1.5"')
    with pytest.raises(InputError, match="not a probability"):
        pie.read_video(root, "set03_video_0001")


def test_traffic_light_with_every_box_clipped_away(root):
    _replace(root / ANNT, "<width>1920</width>", "<width>1</width>")
    video = pie.read_video(root, "set01_video_0001")
    lights = [o for o in video.objects if o.kind == "traffic_light"]
    assert lights and all(o.n_frames == 0 and o.behaviour["state"].shape == (0,) for o in lights)
    assert video.context["traffic_light"].sum() == 0 and video.clipped_boxes > 0


OBD = Path("annotations_vehicle/set01/video_0001_obd.xml")


@pytest.mark.parametrize("old, new, message", [
    ('<frame id="1" ', '<frame id="0" ', "frame 0: frame 0 occurs twice"),
    ('OBD_speed="0.0" ', "", "frame 0: OBD_speed is missing"),
    ('heading_angle="0.20" ', "", "frame 0: heading_angle is missing"),
    ('OBD_speed="0.0"', 'OBD_speed="-40"', "frame 0: OBD_speed is '-40', outside 0..400"),
    ('OBD_speed="0.0"', 'OBD_speed="90000"', "frame 0: OBD_speed is '90000', outside 0..400"),
    ('latitude="0.30"', 'latitude="200"', "frame 0: latitude is '200', outside -90..90"),
    ('longitude="0.40"', 'longitude="-181"', "frame 0: longitude is '-181', outside -180..180"),
    ('accX="0.80"', 'accX="0_8"', "frame 0: accX is '0_8', not a number"),
])
def test_bad_obd_frames_name_file_and_frame(root, old, new, message):
    _replace(root / OBD, old, new)
    with pytest.raises(InputError, match=message) as error:
        pie.read_video(root, "set01_video_0001")
    assert str(root / OBD) in str(error.value)


def test_obd_fields_other_than_speed_and_heading_may_be_absent(root):
    _replace(root / OBD, 'GPS_speed="0.00" ', "", count=N)
    _replace(root / OBD, 'gyroZ="1.30"', 'gyroZ="-1e6"')
    video = pie.read_video(root, "set01_video_0001")
    assert video.context["vehicle_known"].all() and video.context["gps_speed"].sum() == 0
    assert video.context["gyro_z"][0] == pytest.approx(-1e6)
