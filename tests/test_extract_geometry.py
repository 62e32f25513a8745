"""Geometry-mode features: hand-computed values, causality and no leak of labels, kinds or attributes."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from stipgraph.cache.schema import APPEARANCE_GROUPS
from stipgraph.datasets import jaad
from stipgraph.datasets.records import Track, Video
from stipgraph.errors import InputError
from stipgraph.extract import geometry
from stipgraph.extract.appearance import group_arrays
from stipgraph.extract.config import FeaturesConfig
from stipgraph.extract.geometry import (
    OBJECT_CLASSES,
    OBJECT_FIELDS,
    PEDESTRIAN_FIELDS,
    backward_velocity,
    build_node_table,
    context_features,
    context_spec,
    extract_video,
    pedestrian_features,
    select_objects,
    union_mask,
)

FEATURE_ARRAYS = (
    "frames", "boxes", "pedestrian", "object_offsets", "object_features", "object_spatial", "object_class",
)  # fmt: skip
REAL_VIDEOS = ("video_0157", "video_0263")  # several bystanders, a group box, occlusion


def config(max_objects: int = 10) -> FeaturesConfig:
    return FeaturesConfig(dataset="jaad", root="unused", out="unused.h5", max_objects=max_objects, progress=False)


def make_track(track_id, frames, boxes, kind="ped", occlusion=None) -> Track:
    frames = np.asarray(frames, dtype=np.int32)
    return Track(
        track_id=track_id,
        kind=kind,
        frames=frames,
        boxes=np.asarray(boxes, dtype=np.float32).reshape(-1, 4),
        occlusion=np.zeros(len(frames), np.int8) if occlusion is None else np.asarray(occlusion, np.int8),
    )


def make_video(tracks, objects=(), n_frames=10, width=1000, height=800) -> Video:
    context = {name: np.zeros(n_frames, np.int8) for name in ("ped_crossing", "ped_sign", "stop_sign")}
    context.update(
        traffic_light=np.zeros(n_frames, np.int8),
        vehicle_action=np.zeros(n_frames, np.int8),
        traffic_known=np.ones(n_frames, np.int8),
        vehicle_known=np.ones(n_frames, np.int8),
    )
    return Video("video_9999", n_frames, width, height, 30.0, list(tracks), context, list(objects), {"road_type": 0})


@pytest.fixture(scope="module")
def real_videos(jaad_root):
    return {video_id: jaad.read_video(jaad_root, video_id) for video_id in REAL_VIDEOS}


def test_backward_velocity_hand_computed():
    frames = np.array([0, 1, 2, 5])
    values = np.array([[0.0], [1.0], [3.0], [9.0]])
    np.testing.assert_allclose(backward_velocity(frames, values, 1, 30.0)[:, 0], [0, 30, 60, 60])
    # lag 5: no box is 5 frames old before frame 5, so the first box is used
    np.testing.assert_allclose(backward_velocity(frames, values, 5, 30.0)[:, 0], [0, 30, 45, 54])


def test_pedestrian_features_hand_computed():
    frames = [0, 1, 4]
    boxes = [[100, 200, 300, 600], [110, 200, 310, 600], [140, 200, 340, 640]]
    features = pedestrian_features(np.array(frames), np.array(boxes), np.array([0, 1, 2]), 1000, 800, 30.0)
    column = {name: features[:, i] for i, name in enumerate(PEDESTRIAN_FIELDS)}
    assert features.shape == (3, len(PEDESTRIAN_FIELDS)) and features.dtype == np.float32
    np.testing.assert_allclose(features[0, :8], [0.1, 0.25, 0.3, 0.75, 0.2, 0.5, 0.2, 0.5], rtol=1e-6)
    assert column["log_aspect"][0] == pytest.approx(math.log(200 / 400))
    assert column["log_height"][2] == pytest.approx(math.log(440 / 800))
    # centre x: 0.20 -> 0.21 in one frame, then -> 0.24 in three frames; per second
    np.testing.assert_allclose(column["vel1_cx"], [0.0, 0.3, 0.3], rtol=1e-5)
    np.testing.assert_allclose(column["vel1_log_h"], [0.0, 0.0, math.log(1.1) / 3 * 30], rtol=1e-5)
    np.testing.assert_allclose(column["vel5_cx"], [0.0, 0.3, 0.04 / 4 * 30], rtol=1e-5)
    np.testing.assert_allclose(column["vel5_cy"], [0.0, 0.0, 0.025 / 4 * 30], rtol=1e-5)
    np.testing.assert_array_equal(features[:, 16:19], np.eye(3))  # occlusion none, part, full
    np.testing.assert_allclose(column["gap"], [1.0, 0.0, 2 / 30], rtol=1e-6)
    np.testing.assert_allclose(column["bottom_margin"], [0.25, 0.25, 0.2], rtol=1e-6)


def test_velocities_are_clipped():
    boxes = np.array([[0, 0, 10, 10], [900, 0, 910, 500]])
    features = pedestrian_features(np.array([0, 1]), boxes, np.zeros(2), 1000, 800, 30.0)
    velocity = dict(zip(PEDESTRIAN_FIELDS, features[1]))
    assert velocity["vel1_cx"] == pytest.approx(geometry.CENTRE_VELOCITY_CLIP)
    assert velocity["vel1_log_h"] == pytest.approx(geometry.SCALE_VELOCITY_CLIP)


def test_union_mask_hand_computed():
    ped = np.array([[0.0, 0.0, 4.0, 4.0], [0.0, 0.0, 4.0, 4.0]])
    obj = np.array([[2.0, 2.0, 4.0, 4.0], [1.0, 0.0, 2.5, 1.0]])
    mask = union_mask(ped, obj).reshape(2, 4, 4)
    expected_corner = np.zeros((4, 4))
    expected_corner[2:, 2:] = 1.0
    np.testing.assert_allclose(mask[0], expected_corner)
    expected_strip = np.zeros((4, 4))
    expected_strip[0] = [0.0, 1.0, 0.5, 0.0]  # x 1..2.5 over unit cells, y 0..1 = top row
    np.testing.assert_allclose(mask[1], expected_strip)


def test_union_mask_of_an_object_outside_the_pedestrian_spans_the_union():
    mask = union_mask(np.array([[0.0, 0.0, 10.0, 10.0]]), np.array([[30.0, 0.0, 40.0, 10.0]])).reshape(4, 4)
    np.testing.assert_allclose(mask[:, 3], 1.0)  # union x 0..40: the object fills the last column
    np.testing.assert_allclose(mask[:, :3], 0.0)


def test_objects_are_nearest_first_without_self_and_capped():
    target = make_track("t", [0, 1], [[0, 0, 10, 10], [0, 0, 10, 10]], kind="beh")
    others = [
        make_track("far", [0], [[30, 0, 40, 10]]),  # centre distance 30
        make_track("near", [0, 1], [[10, 0, 20, 10], [50, 0, 60, 10]]),  # 10, then 50
        make_track("mid", [0], [[0, 20, 10, 30]]),  # 20
        make_track("tie", [0], [[-10, 0, 0, 10]], kind="people"),  # 10, after `near` in reader order
    ]
    video = make_video([target] + others)
    table = build_node_table(video)
    box_index, row = select_objects(table, 0, target.frames, target.boxes, max_objects=3)
    owners = table.owner[row]
    np.testing.assert_array_equal(box_index, [0, 0, 0, 1])
    np.testing.assert_array_equal(owners, [2, 4, 3, 2])  # near, tie, mid; frame 1: near only
    arrays = extract_video(video, config(max_objects=3))["tracks"]["t"]
    np.testing.assert_array_equal(arrays["object_offsets"], [0, 3, 4])
    assert arrays["object_features"].shape == (4, len(OBJECT_FIELDS))
    assert arrays["object_spatial"].shape == (4, 8)


def test_non_person_objects_carry_their_class_and_persons_of_any_kind_are_class_zero():
    target = make_track("t", [0], [[0, 0, 10, 10]], kind="beh")
    group = make_track("g", [0], [[20, 0, 30, 10]], kind="people")
    car = make_track("car", [0], [[40, 0, 80, 30]], kind="vehicle")
    light = make_track("light", [0], [[100, 0, 105, 20]], kind="traffic_light")
    arrays = extract_video(make_video([target, group], objects=[car, light]), config())["tracks"]["t"]
    expected = [0, OBJECT_CLASSES.index("vehicle"), OBJECT_CLASSES.index("traffic_light")]
    np.testing.assert_array_equal(arrays["object_class"], expected)
    assert OBJECT_CLASSES == ("person", "vehicle", "traffic_light", "sign", "crosswalk", "transit_station")


def test_object_velocity_is_its_own_and_relative_to_the_pedestrian():
    still = make_track("t", [0, 1], [[0, 0, 100, 100], [0, 0, 100, 100]], kind="beh")
    moving = make_track("m", [0, 1], [[200, 0, 300, 100], [210, 0, 310, 100]])
    arrays = extract_video(make_video([still, moving]), config())["tracks"]
    column = {name: i for i, name in enumerate(OBJECT_FIELDS)}
    seen_by_still = arrays["t"]["object_features"][1]
    assert seen_by_still[column["vel5_cx"]] == pytest.approx(10 / 1000 * 30)
    assert seen_by_still[column["rel_vel5_cx"]] == pytest.approx(10 / 1000 * 30)
    seen_by_moving = arrays["m"]["object_features"][1]
    assert seen_by_moving[column["vel5_cx"]] == pytest.approx(0.0)
    assert seen_by_moving[column["rel_vel5_cx"]] == pytest.approx(-10 / 1000 * 30)
    np.testing.assert_allclose(seen_by_still[column["x1"] : column["y2"] + 1], [0.21, 0.0, 0.31, 0.125], rtol=1e-6)


def test_feature_widths_match_field_names(real_videos):
    video = real_videos["video_0157"]
    features = extract_video(video, config())
    assert features["context"].shape == (video.n_frames, len(context_spec("jaad").fields))
    for track in video.tracks:
        arrays = features["tracks"][track.track_id]
        assert arrays["pedestrian"].shape == (track.n_frames, len(PEDESTRIAN_FIELDS))
        assert arrays["object_features"].shape[1] == len(OBJECT_FIELDS)
        assert np.isfinite(arrays["pedestrian"]).all() and np.isfinite(arrays["object_features"]).all()
        assert np.all(np.diff(arrays["object_offsets"]) <= 10)
    assert len(set(PEDESTRIAN_FIELDS)) == len(PEDESTRIAN_FIELDS) and len(set(OBJECT_FIELDS)) == len(OBJECT_FIELDS)


def _truncate_after(video: Video, last_frame: int) -> Video:
    """The video as a causal observer saw it at `last_frame`: every later box removed."""
    changed = copy.deepcopy(video)
    for track in changed.tracks + changed.objects:
        keep = track.frames <= last_frame
        track.frames, track.boxes, track.occlusion = track.frames[keep], track.boxes[keep], track.occlusion[keep]
        track.behaviour = {name: values[keep] for name, values in track.behaviour.items()}
    changed.tracks = [t for t in changed.tracks if t.n_frames]
    return changed


def _perturb_after(video: Video, last_frame: int, seed: int) -> Video:
    """The video with every box, occlusion and context value after `last_frame` changed."""
    rng = np.random.default_rng(seed)
    changed = copy.deepcopy(video)
    for track in changed.tracks:
        later = track.frames > last_frame
        shift = rng.uniform(-50, 50, size=(int(later.sum()), 1)).astype(np.float32)
        track.boxes[later] = np.clip(track.boxes[later] + shift, 0, [video.width, video.height] * 2)
        track.occlusion[later] = rng.integers(0, 3, size=int(later.sum()))
    for values in changed.context.values():
        values[last_frame + 1 :] = rng.integers(0, 2, size=len(values) - last_frame - 1)
    return changed


def _assert_same_up_to(before: dict, after: dict, last_frame: int) -> None:
    np.testing.assert_array_equal(before["context"][: last_frame + 1], after["context"][: last_frame + 1])
    for track_id, arrays in after["tracks"].items():
        reference = before["tracks"][track_id]
        n = int(np.searchsorted(reference["frames"], last_frame, side="right"))
        m = int(reference["object_offsets"][n])
        assert n > 0 or arrays["frames"][0] > last_frame
        for name in ("frames", "boxes", "pedestrian"):
            np.testing.assert_array_equal(arrays[name][:n], reference[name][:n], err_msg=f"{track_id} {name}")
        np.testing.assert_array_equal(arrays["object_offsets"][: n + 1], reference["object_offsets"][: n + 1])
        for name in ("object_features", "object_spatial", "object_class"):
            np.testing.assert_array_equal(arrays[name][:m], reference[name][:m], err_msg=f"{track_id} {name}")


@pytest.mark.parametrize("video_id", REAL_VIDEOS)
@pytest.mark.parametrize("fraction", [0.2, 0.6])
def test_features_are_causal(real_videos, video_id, fraction):
    video = real_videos[video_id]
    last_frame = int(video.n_frames * fraction)
    before = extract_video(video, config())
    truncated = extract_video(_truncate_after(video, last_frame), config())
    _assert_same_up_to(before, truncated, last_frame)
    perturbed = extract_video(_perturb_after(video, last_frame, seed=1), config())
    _assert_same_up_to(before, perturbed, last_frame)
    changed = [
        not np.array_equal(perturbed["tracks"][t]["pedestrian"], before["tracks"][t]["pedestrian"])
        for t in before["tracks"]
        if before["tracks"][t]["frames"][-1] > last_frame
    ]
    assert any(changed), "the perturbation should change later features"


def test_labels_attributes_and_kind_do_not_reach_features(real_videos):
    video = real_videos["video_0263"]
    rng = np.random.default_rng(7)
    changed = copy.deepcopy(video)
    rotate = {"beh": "ped", "ped": "people", "people": "beh"}
    for track in changed.tracks:
        track.kind = rotate[track.kind]
        track.old_id = "renamed"
        track.behaviour = {n: rng.integers(-1, 2, track.n_frames).astype(np.int8) for n in ("cross", "action", "look")}
        track.attributes = {"crossing": 1, "crossing_point": int(track.frames[0]), "age": 3, "decision_point": 5}
    kinds = {t.kind for t in video.tracks}
    assert {"beh", "ped", "people"} <= kinds, "the video should hold every track kind"
    before, after = extract_video(video, config()), extract_video(changed, config())
    np.testing.assert_array_equal(before["context"], after["context"])
    for track_id in before["tracks"]:
        for name in FEATURE_ARRAYS:
            a, b = before["tracks"][track_id][name], after["tracks"][track_id][name]
            assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), f"{track_id} {name}"
    assert all(track.appearance for track in video.tracks if track.kind != "people")
    for track, other in zip(video.tracks, changed.tracks, strict=True):  # nor the appearance groups
        for name, values in group_arrays(track, APPEARANCE_GROUPS).items():
            assert values.tobytes() == group_arrays(other, APPEARANCE_GROUPS)[name].tobytes(), (track.track_id, name)
    labelled = [t.track_id for t in video.tracks if t.kind == "beh"]
    assert before["tracks"][labelled[0]]["labels"].keys() >= {"cross"}
    cross_before = before["tracks"][labelled[0]]["labels"]["cross"]
    assert not np.array_equal(cross_before, after["tracks"][labelled[0]]["labels"]["cross"])


def test_jaad_context_columns(real_videos):
    video = real_videos["video_0157"]
    spec = context_spec("jaad")
    context = context_features(video, spec)
    column = {name: context[:, i] for i, name in enumerate(spec.fields)}
    for name in ("ped_crossing", "ped_sign", "stop_sign", "traffic_known", "vehicle_known"):
        np.testing.assert_array_equal(column[name], video.context[name])
    for code, word in enumerate(("stopped", "moving_slow", "moving_fast", "decelerating", "accelerating")):
        np.testing.assert_array_equal(column[f"vehicle_action={word}"], video.context["vehicle_action"] == code)
    for code, word in enumerate(("n/a", "red", "green")):
        np.testing.assert_array_equal(column[f"traffic_light={word}"], video.context["traffic_light"] == code)
    road = [column[f"road_type={w}"] for w in ("street", "parking_lot", "garage")]
    np.testing.assert_array_equal(np.stack(road, axis=1), np.eye(3)[[video.scene["road_type"]] * video.n_frames])
    counts = np.zeros(video.n_frames)
    for track in video.tracks:
        counts[track.frames] += 1
    np.testing.assert_allclose(column["n_persons"], counts / 10, rtol=1e-6)
    assert counts.max() >= 3


def test_unknown_road_type_is_all_zero():
    video = make_video([make_track("t", [0], [[0, 0, 10, 10]])])
    video.scene = {}
    spec = context_spec("jaad")
    context = context_features(video, spec)
    assert not context[:, [i for i, f in enumerate(spec.fields) if f.startswith("road_type=")]].any()


def test_context_missing_from_the_video_is_an_input_error():
    video = make_video([make_track("t", [0], [[0, 0, 10, 10]])])
    del video.context["stop_sign"]
    with pytest.raises(InputError, match="stop_sign"):
        context_features(video, context_spec("jaad"))


def test_another_dataset_gets_its_context_from_its_manifest(monkeypatch):
    manifest = {
        "vocabularies": {"light": ["n/a", "red", "green"]},
        "context": {"binary": ["crosswalk"], "categorical": {"signal": "light"}, "scalar": {"obd_speed": 50.0}},
    }
    monkeypatch.setattr(geometry, "load_manifest", lambda name: manifest)
    spec = context_spec("stip")
    assert spec.fields == ("crosswalk", "signal=n/a", "signal=red", "signal=green", "obd_speed", "n_persons")
    video = make_video([make_track("t", [0, 1], [[0, 0, 10, 10]] * 2)], n_frames=2)
    video.context = {"crosswalk": np.array([0, 1]), "signal": np.array([2, -1]), "obd_speed": np.array([25.0, 0.0])}
    np.testing.assert_allclose(context_features(video, spec), [[0, 0, 0, 1, 0.5, 0.1], [1, 0, 0, 0, 0.0, 0.1]])


def test_dataset_without_a_context_spec_is_refused(monkeypatch):
    monkeypatch.setattr(geometry, "load_manifest", lambda name: {})
    with pytest.raises(InputError, match="no context specification"):
        context_spec("another_dataset")


def test_empty_video_and_empty_track():
    video = make_video([make_track("t", [], [])])
    features = extract_video(video, config())
    arrays = features["tracks"]["t"]
    assert arrays["pedestrian"].shape == (0, len(PEDESTRIAN_FIELDS))
    np.testing.assert_array_equal(arrays["object_offsets"], [0])
    assert features["context"].shape == (10, len(context_spec("jaad").fields))
