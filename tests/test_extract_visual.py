"""Visual-mode extraction on tiny synthetic videos: layout, agreement with geometry mode, batching, side views."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from stipgraph.cache import writer as cache_writer
from stipgraph.cache.spatial import spatial_vector
from stipgraph.datasets.records import Track, Video
from stipgraph.errors import InputError
from stipgraph.extract import geometry
from stipgraph.extract.encoders import load_encoder
from stipgraph.extract.masks import (
    box_mask,
    context_mask_image,
    pedestrian_crop,
    union_mask_image,
)
from stipgraph.extract.run import video_part
from stipgraph.extract.segmenters import (
    CLASSES,
    PERSON,
    VEHICLE,
    GroundTruthSegmenter,
    SceneObject,
)
from stipgraph.extract.video import iter_frames
from stipgraph.extract.visual import (
    VIEW_OFFSETS,
    SideView,
    extract_video_visual,
    select_objects,
    shift_side_view_boxes,
    shift_side_view_objects,
    stip_side_views,
    visual_feature_mode,
)
from stipgraph.io import canonical_json

torch.set_num_threads(1)
WIDTH, HEIGHT, N_FRAMES, SIZE = 64, 48, 12, 32


def write_video(path: Path, n_frames: int = N_FRAMES, seed: int = 0) -> Path:
    """A small mp4 of smooth random blobs that change every frame."""
    rng = np.random.default_rng(seed)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 30, (WIDTH, HEIGHT))
    for index in range(n_frames):
        frame = cv2.resize(rng.integers(0, 256, (6, 8, 3), dtype=np.uint8), (WIDTH, HEIGHT), interpolation=cv2.INTER_LINEAR)
        frame[(index * 3) % HEIGHT, :] = 255
        writer.write(frame)
    writer.release()
    return path


def track(track_id: str, kind: str, frames, boxes, behaviour=None) -> Track:
    frames = np.asarray(frames, np.int32)
    return Track(
        track_id=track_id,
        kind=kind,
        frames=frames,
        boxes=np.asarray(boxes, np.float32).reshape(-1, 4),
        occlusion=np.zeros(len(frames), np.int8),
        behaviour=behaviour or {},
    )


def moving(frames, x0, y0, w, h, dx) -> np.ndarray:
    return np.array([[x0 + dx * i, y0, x0 + dx * i + w, y0 + h] for i in range(len(frames))], np.float32)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    folder = tmp_path_factory.mktemp("visual")
    path = write_video(folder / "v.mp4")
    beh_frames = [1, 2, 3, 5, 8]
    video = Video(
        video_id="v",
        n_frames=N_FRAMES,
        width=WIDTH,
        height=HEIGHT,
        fps=30.0,
        tracks=[
            track("0_1b", "beh", beh_frames, moving(beh_frames, 4, 10, 10, 24, 2),
                  {"cross": np.array([0, 0, 1, 1, 1], np.int8)}),
            track("0_2", "ped", [2, 3, 4, 8], moving(range(4), 40, 8, 8, 20, -1)),
            track("0_3", "ped", [8], [[20, 20, 30, 40]]),
        ],
        objects=[track("car", "vehicle", [3, 4, 5], moving(range(3), 30, 30, 30, 14, 1))],
    )
    random = load_encoder("random", seed=0, input_size=SIZE)
    other = load_encoder("random", seed=1, input_size=SIZE)
    return path, video, random, other


def test_shift_side_view_boxes():
    boxes = np.array([[10, 20, 30, 40], [0, 0, 5, 5]], np.float32)
    np.testing.assert_array_equal(shift_side_view_boxes(boxes, "left", 100), [[-90, 20, -70, 40], [-100, 0, -95, 5]])
    np.testing.assert_array_equal(shift_side_view_boxes(boxes, "right", 100), [[110, 20, 130, 40], [100, 0, 105, 5]])
    np.testing.assert_array_equal(shift_side_view_boxes(boxes, "front", 100), boxes)
    assert shift_side_view_boxes(np.zeros((0, 4)), "left", 100).shape == (0, 4)
    with pytest.raises(ValueError):
        shift_side_view_boxes(boxes, "rear", 100)


def test_view_offsets_match_the_stip_manifest():
    from stipgraph.datasets.manifest import load_manifest

    assert VIEW_OFFSETS == load_manifest("stip")["view_offsets"]


def test_shift_side_view_objects_moves_masks_and_renames_tracks():
    mask, origin = box_mask([2, 3, 6, 8])
    shifted = shift_side_view_objects([SceneObject(VEHICLE, np.array([2, 3, 6, 8], np.float32), mask, origin, "t1")], "right", 50)[0]
    np.testing.assert_array_equal(shifted.box, [52, 3, 56, 8])
    assert shifted.origin == (52, 3) and shifted.track_id == "right:t1"


def test_select_objects_skips_self_and_keeps_nearest():
    ped = np.array([10, 10, 20, 30], np.float32)

    def obj(box, track_id=None, class_id=PERSON):
        mask, origin = box_mask(box)
        return SceneObject(class_id, np.asarray(box, np.float32), mask, origin, track_id)

    objects = [
        obj([10, 10, 20, 30], "me"),  # the target's own annotated box
        obj([11, 10, 21, 30]),  # a detection of the target (IoU 0.82)
        obj([11, 10, 21, 30], class_id=VEHICLE),  # a vehicle there is not the target
        obj([40, 10, 50, 30], "other"),  # far
        obj([22, 10, 32, 30], "near"),
    ]
    assert select_objects(ped, "me", objects, 10) == [2, 4, 3]
    assert select_objects(ped, "me", objects, 2) == [2, 4]
    assert select_objects(ped, "me", objects, 0) == []


def test_layout_matches_the_cache_writer_and_geometry(scene, tmp_path):
    path, video, encoder, mask_encoder = scene
    timings: dict[str, float] = {}
    features = extract_video_visual(video, path, GroundTruthSegmenter(), encoder, mask_encoder, max_objects=2, batch_size=5, timings=timings)
    assert features["context"].shape == (N_FRAMES, 512)
    beh = features["tracks"]["0_1b"]
    assert beh["pedestrian"].shape == (5, 512)
    np.testing.assert_array_equal(beh["labels"]["cross"], [0, 0, 1, 1, 1])

    table = geometry.build_node_table(video)
    for index, track_ in enumerate(video.tracks):
        got = features["tracks"][track_.track_id]
        want = geometry.extract_track(video, index, table, max_objects=2)
        for name in ("frames", "boxes", "object_offsets", "object_class"):
            np.testing.assert_array_equal(got[name], want[name], err_msg=f"{track_.track_id} {name}")
        np.testing.assert_allclose(got["object_spatial"], want["object_spatial"], atol=1e-6)
        assert got["object_features"].shape == (len(want["object_class"]), 512)
        assert np.all(np.isfinite(got["pedestrian"])) and np.all(np.isfinite(got["object_features"]))

    unused = sorted(set(range(N_FRAMES)) - {1, 2, 3, 4, 5, 8})
    assert not features["context"][unused].any()
    assert features["context"][[1, 2, 3, 4, 5, 8]].any(axis=1).all()
    assert timings["frames"] == 6 and timings["appearance_images"] == 5 + 4 + 1

    mode = visual_feature_mode(lambda v: path, GroundTruthSegmenter(), encoder, mask_encoder, max_objects=2)
    assert mode.object_classes == CLASSES and len(mode.pedestrian_fields) == 512
    parts = cache_writer.open_parts(tmp_path / "x.h5.parts", canonical_json({"t": 1}))
    cache_writer.write_video_part(parts, video_part(video), features, mode, "digest")


def test_features_are_the_encoders_of_the_crops(scene):
    path, video, encoder, mask_encoder = scene
    features = extract_video_visual(video, path, GroundTruthSegmenter(), encoder, mask_encoder, max_objects=3, batch_size=4)
    frame = dict(iter_frames(path, [3]))[3]
    beh = video.tracks[0]
    row = 2  # frame 3
    ped_box = beh.boxes[row]
    expected = encoder.encode(pedestrian_crop(frame, ped_box, SIZE)[None])[0]
    np.testing.assert_allclose(features["tracks"]["0_1b"]["pedestrian"][row], expected, rtol=1e-4, atol=1e-5)

    got = features["tracks"]["0_1b"]
    start, stop = got["object_offsets"][row], got["object_offsets"][row + 1]
    objects = GroundTruthSegmenter().segment(video, 3, frame)
    chosen = select_objects(ped_box, beh.track_id, objects, 3)
    assert stop - start == len(chosen) == 2  # the bystander and the car
    images = np.stack([union_mask_image(ped_box, objects[i].box, objects[i].mask, objects[i].origin, SIZE) for i in chosen])
    np.testing.assert_allclose(got["object_features"][start:stop], mask_encoder.encode(images), rtol=1e-4, atol=1e-5)
    context = context_mask_image([(o.mask, o.origin) for o in objects], np.array([0, 0, WIDTH, HEIGHT]), SIZE)
    np.testing.assert_allclose(features["context"][3], mask_encoder.encode(context[None])[0], rtol=1e-4, atol=1e-5)


def test_batch_size_does_not_change_features(scene):
    path, video, encoder, mask_encoder = scene
    one = extract_video_visual(video, path, GroundTruthSegmenter(), encoder, mask_encoder, max_objects=2, batch_size=1)
    many = extract_video_visual(video, path, GroundTruthSegmenter(), encoder, mask_encoder, max_objects=2, batch_size=64)
    np.testing.assert_allclose(one["context"], many["context"], rtol=1e-4, atol=1e-5)
    for track_id in one["tracks"]:
        for name in ("pedestrian", "object_features"):
            np.testing.assert_allclose(one["tracks"][track_id][name], many["tracks"][track_id][name], rtol=1e-4, atol=1e-5)


def test_freed_memory_is_returned_every_few_frames_without_changing_features(scene, monkeypatch):
    from stipgraph.extract import visual

    path, video, encoder, mask_encoder = scene
    plain = extract_video_visual(video, path, GroundTruthSegmenter(), encoder, mask_encoder, max_objects=2)
    calls = []
    monkeypatch.setattr(visual, "TRIM_EVERY_FRAMES", 2)
    monkeypatch.setattr(visual, "RELEASE_FREE_MEMORY", lambda: calls.append(1))
    trimmed = extract_video_visual(video, path, GroundTruthSegmenter(), encoder, mask_encoder, max_objects=2)
    decoded = len({int(f) for t in video.tracks for f in t.frames})
    assert len(calls) == decoded // 2 > 0
    np.testing.assert_array_equal(plain["context"], trimmed["context"])
    visual._malloc_trim()()  # the real call (glibc) or the no-op elsewhere: must not raise


class RecordingSegmenter(GroundTruthSegmenter):
    def __init__(self):
        super().__init__()
        self.seen: list[tuple[int, tuple[int, ...]]] = []

    def segment(self, video, frame_index, rgb=None):
        self.seen.append((frame_index, rgb.shape))
        return super().segment(video, frame_index, rgb)


def test_only_needed_frames_are_decoded_in_order(scene):
    path, video, encoder, mask_encoder = scene
    recorder = RecordingSegmenter()
    extract_video_visual(video, path, recorder, encoder, mask_encoder, max_objects=1)
    assert recorder.seen == [(f, (HEIGHT, WIDTH, 3)) for f in (1, 2, 3, 4, 5, 8)]


def test_box_descriptors_are_appended(scene):
    path, video, encoder, mask_encoder = scene
    features = extract_video_visual(video, path, GroundTruthSegmenter(), encoder, mask_encoder, max_objects=0, box_descriptors=True)
    beh = features["tracks"]["0_1b"]
    assert beh["pedestrian"].shape == (5, 512 + len(geometry.PEDESTRIAN_FIELDS))
    want = geometry.pedestrian_features(video.tracks[0].frames, video.tracks[0].boxes, video.tracks[0].occlusion, WIDTH, HEIGHT, 30.0)
    np.testing.assert_allclose(beh["pedestrian"][:, 512:], want)
    assert beh["object_features"].shape == (0, 512) and beh["object_spatial"].shape == (0, 8)
    np.testing.assert_array_equal(beh["object_offsets"], np.zeros(6))


class FixedSegmenter:
    """Finds one truck at the same place in every frame of its view."""

    identity = "fixed"

    def segment(self, video, frame_index, rgb):
        mask, origin = box_mask([40, 20, 60, 40])
        return [SceneObject(VEHICLE, np.array([40, 20, 60, 40], np.float32), mask, origin)]


def three_camera_video() -> Video:
    front = track("f1", "beh", [0, 1], [[10, 10, 20, 40], [12, 10, 22, 40]])
    left = track("left:7", "ped", [1], [[30, 5, 40, 35]])
    left.attributes = {"camera": "left", "x_offset": -WIDTH}
    return Video("s", 3, WIDTH, HEIGHT, 20.0, tracks=[front, left])


def test_side_camera_tracks_are_cropped_from_their_view_and_join_shifted(scene, tmp_path):
    path, _, encoder, mask_encoder = scene
    left_path = write_video(tmp_path / "left.mp4", n_frames=3, seed=3)
    video = three_camera_video()
    features = extract_video_visual(
        video, path, GroundTruthSegmenter(), encoder, mask_encoder, max_objects=5, side_views=[SideView("left", left_path)]
    )
    left_frame = dict(iter_frames(left_path, [1]))[1]
    side = features["tracks"]["left:7"]
    expected = encoder.encode(pedestrian_crop(left_frame, [30, 5, 40, 35], SIZE)[None])[0]
    np.testing.assert_allclose(side["pedestrian"][0], expected, rtol=1e-4, atol=1e-5)

    front = features["tracks"]["f1"]
    np.testing.assert_array_equal(front["object_offsets"], [0, 0, 1])  # the side pedestrian, in frame 1 only
    shifted = np.array([[30 - WIDTH, 5, 40 - WIDTH, 35]], np.float32)
    np.testing.assert_allclose(front["object_spatial"], spatial_vector([12, 10, 22, 40], shifted, WIDTH, HEIGHT), atol=1e-6)
    np.testing.assert_allclose(side["object_spatial"], spatial_vector(shifted[0], [[12, 10, 22, 40]], WIDTH, HEIGHT), atol=1e-6)
    assert front["object_class"].tolist() == side["object_class"].tolist() == [PERSON]


def test_side_view_segmenter_objects_are_shifted(scene, tmp_path):
    path, _, encoder, mask_encoder = scene
    right_path = write_video(tmp_path / "right.mp4", n_frames=3, seed=4)
    video = three_camera_video()
    video.tracks = video.tracks[:1]
    features = extract_video_visual(
        video, path, GroundTruthSegmenter(), encoder, mask_encoder, max_objects=5,
        side_views=[SideView("right", right_path, FixedSegmenter())],
    )
    front = features["tracks"]["f1"]
    np.testing.assert_array_equal(front["object_offsets"], [0, 1, 2])
    assert front["object_class"].tolist() == [VEHICLE, VEHICLE]
    truck = np.array([[40 + WIDTH, 20, 60 + WIDTH, 40]], np.float32)
    np.testing.assert_allclose(front["object_spatial"][0], spatial_vector([10, 10, 20, 40], truck, WIDTH, HEIGHT)[0], atol=1e-6)


def test_side_camera_track_without_its_video_is_an_input_error(scene):
    path, _, encoder, mask_encoder = scene
    with pytest.raises(InputError, match="left camera, but no left video"):
        extract_video_visual(three_camera_video(), path, GroundTruthSegmenter(), encoder, mask_encoder)


def test_track_frames_outside_the_video_are_an_input_error(scene):
    path, video, encoder, mask_encoder = scene
    bad = Video("v", 4, WIDTH, HEIGHT, 30.0, tracks=[track("t", "ped", [2, 6], [[0, 0, 5, 5]] * 2)])
    with pytest.raises(InputError, match="outside the video's 4 frames"):
        extract_video_visual(bad, path, GroundTruthSegmenter(), encoder, mask_encoder)


def test_stip_side_views(tmp_path):
    video = three_camera_video()
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "s_idx99.mkv").write_bytes(b"")
    sides = stip_side_views(tmp_path, video, camera_views={"idx00": "front", "idx98": "left", "idx99": "right"})
    assert [(v.view, v.video_path.name, v.segmenter) for v in sides] == [("left", "s_idx98.mkv", None)]
    fixed = FixedSegmenter()
    with_objects = stip_side_views(tmp_path, video, {"idx00": "front", "idx98": "left", "idx99": "right"}, fixed)
    assert [(v.view, v.video_path.name) for v in with_objects] == [("left", "s_idx98.mkv"), ("right", "s_idx99.mkv")]


@pytest.mark.slow
def test_synthetic_jaad_video_end_to_end(tmp_path):
    from stipgraph.datasets import jaad, synth

    root = synth.generate("jaad", tmp_path / "jaad", videos=1, seed=0, frames=30)
    video_id = jaad.list_videos(root)[0]
    video = jaad.read_video(root, video_id)
    path = root / "JAAD_clips" / f"{video_id}.mp4"
    encoder = load_encoder("random", input_size=SIZE)
    mode = visual_feature_mode(lambda v: path, GroundTruthSegmenter(), encoder, encoder, max_objects=3, batch_size=16)
    features = mode.extract_video(video)
    parts = cache_writer.open_parts(tmp_path / "x.h5.parts", canonical_json({"t": 1}))
    cache_writer.write_video_part(parts, video_part(video), features, mode, "digest")
    assert set(features["tracks"]) == {t.track_id for t in video.tracks}
    table = geometry.build_node_table(video)
    for index, track_ in enumerate(video.tracks):
        want = geometry.extract_track(video, index, table, max_objects=3)
        np.testing.assert_array_equal(features["tracks"][track_.track_id]["object_class"], want["object_class"])


@pytest.mark.slow
def test_synthetic_stip_three_cameras_and_instances(tmp_path):
    from stipgraph.datasets import stip, synth
    from stipgraph.extract.segmenters import StipInstanceSegmenter

    root = synth.generate("stip", tmp_path / "stip", videos=1, seed=0, frames=30)
    video = stip.read_video(root, stip.list_videos(root)[0])
    cameras = {"idx00": "front", "idx98": "left", "idx99": "right"}
    all_sides = [SideView(view, stip.video_path(root, video.video_id, camera)) for camera, view in cameras.items() if view != "front"]
    side_tracks = {t.attributes["camera"] for t in video.tracks} - {"front"}
    assert {side.view for side in stip_side_views(root, video, cameras)} == side_tracks
    encoder = load_encoder("random", input_size=SIZE)
    for segmenter in (GroundTruthSegmenter(), StipInstanceSegmenter(root)):
        mode = visual_feature_mode(
            lambda v: stip.video_path(root, v.video_id), segmenter, encoder, encoder, max_objects=4,
            side_views=lambda v: all_sides,
        )
        features = mode.extract_video(video)
        parts = cache_writer.open_parts(tmp_path / f"{segmenter.identity}.parts", canonical_json({"t": 1}))
        cache_writer.write_video_part(parts, video_part(video), features, mode, "digest")
    instance_classes = np.concatenate([a["object_class"] for a in features["tracks"].values()])
    assert len(instance_classes) and set(instance_classes.tolist()) <= set(range(len(CLASSES)))
