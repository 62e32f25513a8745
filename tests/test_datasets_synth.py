"""Tests of the synthetic generator: determinism, format fidelity through the real readers, the planted rule."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import cv2
import numpy as np
import pytest

from stipgraph.datasets import jaad, pie, stip, stip_masks
from stipgraph.datasets.synth import generate, read_report
from stipgraph.datasets.synth.generate import scene_seed
from stipgraph.datasets.synth.render import render_view
from stipgraph.datasets.synth.scene import simulate_scene
from stipgraph.errors import InputError

FRAMES = 60


def _annotation_files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.suffix not in (".mp4", ".mkv")}


def _decode(path: Path) -> list[np.ndarray]:
    capture = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        frames.append(frame)
    capture.release()
    return frames


@pytest.fixture(scope="module")
def jaad_roots(tmp_path_factory) -> tuple[Path, Path]:
    base = tmp_path_factory.mktemp("synth_jaad")
    first = generate("jaad", base / "a", videos=2, seed=3, frames=FRAMES)
    second = generate("jaad", base / "b", videos=2, seed=3, frames=FRAMES)
    return first, second


@pytest.fixture(scope="module")
def pie_root(tmp_path_factory) -> Path:
    return generate("pie", tmp_path_factory.mktemp("synth_pie") / "pie", videos=3, seed=1, frames=FRAMES,
                    write_videos=False)


@pytest.fixture(scope="module")
def stip_root(tmp_path_factory) -> Path:
    return generate("stip", tmp_path_factory.mktemp("synth_stip") / "stip", videos=1, seed=2, frames=FRAMES)


def test_same_seed_gives_identical_annotations_and_frames(jaad_roots):
    first, second = jaad_roots
    files = _annotation_files(first)
    assert files == _annotation_files(second)
    assert "annotations/video_0001.xml" in files and "split_ids/default/train.txt" in files
    for video in ("video_0001", "video_0002"):
        a = _decode(first / "JAAD_clips" / f"{video}.mp4")
        b = _decode(second / "JAAD_clips" / f"{video}.mp4")
        assert np.array_equal(a[0], b[0]) and np.array_equal(a[-1], b[-1])


def test_different_seed_differs(jaad_roots, tmp_path):
    other = generate("jaad", tmp_path / "c", videos=2, seed=4, frames=FRAMES, write_videos=False)
    first = _annotation_files(jaad_roots[0])
    second = _annotation_files(other)
    assert first["annotations/video_0001.xml"] != second["annotations/video_0001.xml"]


def test_jaad_reader_sees_what_the_generator_reports(jaad_roots):
    root = jaad_roots[0]
    report = read_report(root)
    counts = {"beh": 0, "ped": 0, "people": 0}
    behaviour = crossing = 0
    for video_id in jaad.list_videos(root):
        video = jaad.read_video(root, video_id)
        assert video.clipped_boxes == 0
        for track in video.tracks:
            counts[track.kind] += 1
            assert np.isfinite(track.boxes).all()
            assert (track.boxes[:, 2] <= video.width).all() and (track.boxes[:, 3] <= video.height).all()
            if track.kind == "beh":
                behaviour += track.n_frames
                crossing += int((track.behaviour["cross"] == 1).sum())
    assert counts == report["totals"]["tracks"]
    assert behaviour == report["totals"]["behaviour_frames"]
    assert crossing / behaviour == pytest.approx(report["totals"]["crossing_fraction"])
    assert jaad.read_splits(root) == {"video_0001": "train", "video_0002": "train"}


def test_videos_decode_to_the_annotated_length_and_size(jaad_roots):
    root = jaad_roots[0]
    for video_id in jaad.list_videos(root):
        video = jaad.read_video(root, video_id)
        frames = _decode(root / "JAAD_clips" / f"{video_id}.mp4")
        assert len(frames) == video.n_frames == FRAMES
        assert frames[0].shape == (video.height, video.width, 3) == (180, 320, 3)


def test_planted_rule_holds_in_the_simulation():
    crossed = 0
    for index in range(12):
        scene = simulate_scene(scene_seed(0, index, "jaad"), 90, 30.0, 160, 90)
        allowed = scene.rule_allows_crossing()
        for agent in scene.agents:
            if agent.kind not in ("pedestrian", "group"):
                continue
            if agent.role != "candidate":
                assert not agent.cross.any()
                continue
            possible = np.flatnonzero(allowed[agent.arrival_frame:]) + agent.arrival_frame
            expected = int(possible[0]) if len(possible) else -1
            assert agent.decision_frame == expected
            if expected >= 0:
                assert agent.onset_frame > agent.decision_frame
                assert not agent.cross[: agent.onset_frame].any()
                if agent.onset_frame < scene.n_frames:
                    assert agent.cross[agent.onset_frame] == 1
                    crossed += 1
            else:
                assert not agent.cross.any()
    assert crossed > 0


def test_planted_rule_holds_in_the_jaad_labels(jaad_roots):
    root = jaad_roots[0]
    words = jaad._manifest()["vocabularies"]
    red = words["traffic_light"].index("red")
    designated = words["designated"].index("D")
    for video_id in jaad.list_videos(root):
        video = jaad.read_video(root, video_id)
        for track in video.tracks:
            if track.kind != "beh":
                continue
            crosses = bool((track.behaviour["cross"] == 1).any())
            if track.attributes["designated"] != designated:
                assert not crosses and track.attributes["crossing"] == -1
            if crosses and track.attributes["crossing_point"] >= 0:
                decision = track.attributes["decision_point"]
                first_crossing = int(track.frames[track.behaviour["cross"] == 1][0])
                assert first_crossing == track.attributes["crossing_point"]
                if decision >= 0 and video.context["traffic_light"][decision] != 0:
                    assert video.context["traffic_light"][decision] == red


def test_pie_output_reads_back(pie_root):
    report = read_report(pie_root)
    boxes = crossing = tracks = 0
    objects: dict[str, int] = {}
    outside_boxes = 0
    for video_id in pie.list_videos(pie_root):
        set_id, video = pie.split_video_id(video_id)
        xml = ET.parse(pie_root / "annotations" / set_id / f"{video}_annt.xml").getroot()
        outside_boxes += sum(box.get("outside") == "1" for box in xml.iter("box"))
        record = pie.read_video(pie_root, video_id)
        for track in record.tracks:
            tracks += 1
            boxes += track.n_frames
            crossing += int((track.behaviour["cross"] == 1).sum())
            assert len(pie.intention_window(track)) >= 1
        for obj in record.objects:
            objects[obj.kind] = objects.get(obj.kind, 0) + 1
        assert record.context["vehicle_known"].all()
    totals = report["totals"]
    expected = (totals["pedestrian_tracks"], totals["pedestrian_boxes"], totals["crossing_boxes"])
    assert (tracks, boxes, crossing) == expected
    assert objects == totals["objects"]
    assert outside_boxes > 0
    assert set(pie.read_splits(pie_root).values()) == {"train", "val", "test"}


def test_pie_crossers_decide_on_red(pie_root):
    for video_id in pie.list_videos(pie_root):
        video = pie.read_video(pie_root, video_id)
        for track in video.tracks:
            if track.attributes["crossing"] == 1:
                critical = track.attributes["critical_point"]
                assert track.attributes["exp_start_point"] <= critical <= track.attributes["crossing_point"]
                if video.context["traffic_light"][critical]:
                    assert video.context["traffic_light"][critical] == 1


def test_stip_output_reads_back(stip_root):
    report = read_report(stip_root)
    (seq,) = stip.list_videos(stip_root)
    stats = report["per_video"][seq]
    gt = stip.read_video(stip_root, seq, source="gt")
    raw = stip.read_video(stip_root, seq, source="raw")
    front_gt = [t for t in gt.tracks if t.attributes["camera"] == "front"]
    assert len(front_gt) == stats["front"]["tracks"]
    assert sum(t.n_frames for t in front_gt) == stats["front"]["gt_boxes"]
    assert sum(int(t.behaviour["cross"].sum()) for t in front_gt) == stats["front"]["gt_crossing_boxes"]
    assert [(t.track_id, t.frames.tolist()) for t in raw.tracks] == [(t.track_id, t.frames.tolist()) for t in gt.tracks]
    dense = stip.read_video(stip_root, seq)
    assert sum(t.n_frames for t in dense.tracks if t.kind == "beh") > stats["front"]["gt_boxes"]
    assert dense.width == 320 and dense.height == 200 and dense.fps == 20.0
    sides = {t.attributes["camera"] for t in dense.tracks} - {"front"}
    for track in dense.tracks:
        offset = {"front": 0, "left": -320, "right": 320}[track.attributes["camera"]]
        assert track.attributes["x_offset"] == offset
    assert sides <= {"left", "right"}
    assert stip.read_splits(stip_root) == {seq: "train"}
    frames = _decode(stip_root / seq / f"{seq}_idx00.mkv")
    assert len(frames) == FRAMES and frames[0].shape == (200, 320, 3)


def test_stip_instances_match_the_rendered_frame(stip_root):
    (seq,) = stip.list_videos(stip_root)
    frame = 20
    assert frame in stip_masks.instance_frames(stip_root, seq)
    scene = simulate_scene(scene_seed(2, 0, "stip"), FRAMES, 20.0, 320, 200)
    view = render_view(scene, frame, "front")
    masks = stip_masks.read_instances(stip_root, seq, frame)
    expected = {(scene.agents[i - 1].class_id, int((view.instances == i).sum()))
                for i in np.unique(view.instances) if i and scene.agents[i - 1].class_id}
    assert {(c, int(m.sum())) for c, m in masks} == expected
    boxes = dict(stip_masks.read_instance_boxes(stip_root, seq, frame))
    for class_id, mask in masks:
        rows, columns = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
        assert [columns[0], rows[0], columns[-1], rows[-1]] in boxes[class_id].tolist()
    persons = stip_masks.read_instances(stip_root, seq, frame, classes=[4])
    assert persons and all(c == 4 for c, _ in persons)


def test_stip_generation_is_deterministic(stip_root, tmp_path):
    again = generate("stip", tmp_path / "stip", videos=1, seed=2, frames=FRAMES)
    assert _annotation_files(again) == _annotation_files(stip_root)
    for camera in ("idx00", "idx98", "idx99"):
        name = f"synth-town-1/synth-town-1_{camera}.mkv"
        assert np.array_equal(_decode(again / name)[0], _decode(stip_root / name)[0])


def test_generate_rejects_bad_arguments(tmp_path):
    with pytest.raises(InputError, match="unknown synthetic format"):
        generate("kitti", tmp_path)
    with pytest.raises(InputError, match="even"):
        generate("jaad", tmp_path, width=321)
    (tmp_path / "notes.txt").write_text("keep me")
    with pytest.raises(InputError, match="not empty"):
        generate("jaad", tmp_path, videos=1, frames=10, write_videos=False, overwrite=True)
    root = generate("jaad", tmp_path / "synth", videos=2, frames=10, write_videos=False)
    generate("jaad", root, videos=1, frames=10, write_videos=False, overwrite=True)
    assert jaad.list_videos(root) == ["video_0001"]
