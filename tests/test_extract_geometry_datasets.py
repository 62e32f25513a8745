"""Geometry mode on STIP and PIE: context specs, three-camera canvas, end to end; JAAD unchanged; memory per video."""

from __future__ import annotations

import copy
import hashlib
import json
import shutil
import tracemalloc
from pathlib import Path

import h5py
import numpy as np
import pytest

from stipgraph.cache.schema import APPEARANCE_GROUPS, video_digest
from stipgraph.datasets.records import Track, Video
from stipgraph.errors import InputError
from stipgraph.extract import geometry
from stipgraph.extract.config import FeaturesConfig
from stipgraph.extract.geometry import (
    OBJECT_CLASSES,
    OBJECT_FIELDS,
    PEDESTRIAN_FIELDS,
    build_node_table,
    context_features,
    context_spec,
    extract_video,
    pedestrian_features,
)
from stipgraph.extract.run import run_features
from stipgraph.graphmodel.settings.options import train_config
from stipgraph.io import canonical_json

JAAD_SMALL_DIGEST = "df9619b178723b97320ce60218687dfcc7ea69615c39adf03b93ee6cba0be103"
"""SHA-256 of the geometry cache of `small_jaad_root` (its field lists, encoder and every video's
`sha256`, which covers all arrays and attributes), computed with the code before STIP and PIE
geometry support: JAAD caches must stay byte-identical."""

PIE_FIELDS = (
    "ped_crossing", "ped_sign", "stop_sign",
    "traffic_light=n/a", "traffic_light=red", "traffic_light=green", "traffic_light=yellow",
    "vehicle_action=stopped", "vehicle_action=moving_slow", "vehicle_action=moving_fast",
    "vehicle_action=decelerating", "vehicle_action=accelerating",
    "obd_speed", "obd_acceleration", "heading_rate", "n_persons", "traffic_known", "vehicle_known",
)  # fmt: skip


def config(dataset: str, max_objects: int = 10) -> FeaturesConfig:
    return FeaturesConfig(dataset=dataset, root="unused", out="unused.h5", max_objects=max_objects, progress=False)


def make_track(track_id, frames, boxes, kind="ped", attributes=None) -> Track:
    frames = np.asarray(frames, dtype=np.int32)
    return Track(
        track_id=track_id,
        kind=kind,
        frames=frames,
        boxes=np.asarray(boxes, dtype=np.float32).reshape(-1, 4),
        occlusion=np.zeros(len(frames), np.int8),
        attributes=dict(attributes or {}),
    )


def _typed(value) -> list:
    value = np.asarray(value)
    return [value.dtype.str, value.tolist()]


def schema2_video_digest(group: h5py.Group, video_id: str) -> str:
    """The video digest as schema 2 wrote it, from a schema-3 video group: its track digests without
    the appearance groups (`schema.video_digest` over what schema 2 stored)."""
    tracks = {}
    for track_id, node in group["tracks"].items():
        digests = {k: v for k, v in json.loads(node.attrs["array_sha256"]).items() if k not in APPEARANCE_GROUPS}
        tracks[track_id] = {"array_sha256": _typed(canonical_json(digests))}
    attrs = {name: _typed(group.attrs[name]) for name in sorted(group.attrs) if name != "sha256"}
    payload = {"attrs": attrs, "tracks": tracks, "video": video_id}
    return hashlib.sha256(canonical_json(payload).encode("utf-8")).hexdigest()


def cache_digest(path: Path) -> str:
    """The JAAD comparison digest of one cache: independent of its root folder and package version, and
    of the appearance groups schema 3 added (so it still proves every schema-2 array unchanged)."""
    with h5py.File(path, "r") as handle:
        keys = ("encoder", "pedestrian_fields", "object_fields", "context_fields", "object_classes", "spatial_fields")
        content = {key: str(handle.attrs[key]) for key in keys}
        content["videos"] = {v: schema2_video_digest(handle["videos"][v], v) for v in sorted(handle["videos"])}
    return hashlib.sha256(json.dumps(content, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def test_jaad_geometry_cache_is_unchanged(tiny_cache):
    with h5py.File(tiny_cache, "r") as handle:
        assert json.loads(handle.attrs["appearance_groups"]) == list(APPEARANCE_GROUPS)
        for video_id in handle["videos"]:
            assert handle["videos"][video_id].attrs["sha256"] == video_digest(handle["videos"][video_id], video_id)
    assert cache_digest(tiny_cache) == JAAD_SMALL_DIGEST


# ------------------------------------------------------------------------------ PIE context


def pie_video() -> Video:
    """Eight frames at 2 fps (a trailing window of 2 frames) with hand-chosen OBD values."""
    n = 8
    context = {
        "ped_crossing": np.array([0, 1, 1, 0, 0, 0, 0, 1], np.int8),
        "ped_sign": np.array([1, 0, 0, 0, 0, 0, 0, 0], np.int8),
        "stop_sign": np.array([0, 0, 0, 0, 0, 0, 1, 0], np.int8),
        "traffic_light": np.array([0, 1, 2, 3, 0, 1, 2, 3], np.int8),
        "traffic_known": np.ones(n, np.int8),
        "obd_speed": np.array([0, 0.5, 10, 30, 30, 31, 5, 40], np.float32),
        "heading_angle": np.array([350, 355, 5, 10, 10, 10, 190, 0], np.float32),
        "vehicle_known": np.array([1, 1, 1, 1, 1, 1, 1, 0], np.int8),
        "vehicle_action": np.full(n, 4, np.int8),  # the reader's (centred) one: must not be used
        "latitude": np.linspace(43.0, 44.0, n).astype(np.float32),
    }
    tracks = [make_track("1_1_1", [0, 1], [[10, 10, 20, 40]] * 2, kind="beh")]
    return Video("set01_video_0001", n, 1920, 1080, 2.0, tracks, context, [], {})


def test_pie_context_columns_hand_computed():
    spec = context_spec("pie")
    assert spec.fields == PIE_FIELDS
    video = pie_video()
    context = context_features(video, spec)
    column = {name: context[:, i] for i, name in enumerate(spec.fields)}
    assert context.shape == (8, len(PIE_FIELDS)) and context.dtype == np.float32
    for name in ("ped_crossing", "ped_sign", "stop_sign", "traffic_known", "vehicle_known"):
        np.testing.assert_array_equal(column[name], video.context[name])
    for code, word in enumerate(("n/a", "red", "green", "yellow")):
        np.testing.assert_array_equal(column[f"traffic_light={word}"], video.context["traffic_light"] == code)
    np.testing.assert_allclose(column["obd_speed"], video.context["obd_speed"] / 50, rtol=1e-6)
    # km/h per s over the last 2 frames (1 s; 0.5 s at frame 1), / 10; frame 7 has no OBD record
    np.testing.assert_allclose(column["obd_acceleration"], [0, 0.1, 1.0, 2.95, 2.0, 0.1, -2.5, 0], atol=1e-6)
    # degrees per s, wrapped (350 -> 5 is +15), / 30; the 180-degree jump at frame 6 is clipped to -3
    np.testing.assert_allclose(column["heading_rate"], [0, 1 / 3, 0.5, 0.5, 1 / 6, 0, -3, 0], atol=1e-6)
    words = ("stopped", "moving_slow", "moving_fast", "decelerating", "accelerating")
    action = np.stack([column[f"vehicle_action={w}"] for w in words], axis=1)
    expected = [0, 0, 4, 4, 4, 2, 3]  # stopped twice, accelerating, moving_fast at +1 km/h/s, decelerating
    np.testing.assert_array_equal(action[:7], np.eye(5)[expected])
    assert not action[7].any(), "a frame without OBD has no vehicle action"
    np.testing.assert_allclose(column["n_persons"], [0.1, 0.1, 0, 0, 0, 0, 0, 0], rtol=1e-6)


def test_pie_context_is_causal():
    video = pie_video()
    before = context_features(video, context_spec("pie"))
    rng = np.random.default_rng(3)
    for last in range(video.n_frames - 1):
        changed = copy.deepcopy(video)
        for values in changed.context.values():
            values[last + 1 :] = rng.integers(0, 4, size=len(values) - last - 1)
        after = context_features(changed, context_spec("pie"))
        np.testing.assert_array_equal(after[: last + 1], before[: last + 1], err_msg=f"frames <= {last}")


def test_pie_objects_follow_object_classes(tmp_path):
    from stipgraph.datasets import pie, synth

    root = synth.generate("pie", tmp_path / "pie", videos=1, seed=0, frames=120, write_videos=False)
    video = pie.read_video(root, pie.list_videos(root)[0])
    kinds = {obj.kind for obj in video.objects}
    assert {"vehicle", "traffic_light", "crosswalk"} <= kinds
    features = extract_video(video, config("pie", max_objects=20))
    x1, y2 = OBJECT_FIELDS.index("x1"), OBJECT_FIELDS.index("y2")
    scale = np.array([video.width, video.height] * 2)
    by_frame: dict[int, list[tuple[np.ndarray, int]]] = {}
    for source in video.tracks + video.objects:
        class_id = 0 if source.kind == "beh" else OBJECT_CLASSES.index(source.kind)
        for frame, box in zip(source.frames.tolist(), source.boxes):
            by_frame.setdefault(frame, []).append((box / scale, class_id))
    seen = set()
    for track in video.tracks:
        arrays = features["tracks"][track.track_id]
        frames = np.repeat(arrays["frames"], np.diff(arrays["object_offsets"]))
        for frame, row, class_id in zip(frames.tolist(), arrays["object_features"], arrays["object_class"]):
            matches = {c for box, c in by_frame[frame] if np.allclose(box, row[x1 : y2 + 1], atol=1e-6)}
            assert matches == {int(class_id)}, f"frame {frame}: object class {class_id}, source classes {matches}"
            seen.add(int(class_id))
    assert {OBJECT_CLASSES.index(k) for k in ("vehicle", "traffic_light", "crosswalk")} <= seen


# ------------------------------------------------------------------------------ STIP


def stip_video(offsets: tuple[int, int] = (1000, -1000)) -> Video:
    """One front pedestrian and one person on each side camera, frame 0, 1000x500 images."""
    tracks = [
        make_track("a", [0], [[400, 100, 500, 300]], kind="beh", attributes={"camera": "front", "x_offset": 0}),
        make_track("right:b", [0], [[100, 100, 200, 300]], attributes={"camera": "right", "x_offset": offsets[0]}),
        make_track("left:c", [0], [[900, 150, 1000, 250]], attributes={"camera": "left", "x_offset": offsets[1]}),
    ]
    tracks[0].behaviour = {"cross": np.array([1], np.int8)}
    context = {"annotated": np.array([1, 0], np.int8), "segment": np.array([1, 1], np.int16)}
    return Video("town_1", 2, 1000, 500, 20.0, tracks, context, [], {"segments": 1})


def test_side_camera_persons_join_the_front_graph_shifted():
    video = stip_video()
    features = extract_video(video, config("stip"))
    front = features["tracks"]["a"]
    np.testing.assert_array_equal(front["object_offsets"], [0, 2])
    # nearest first: the left person (canvas x -100..0, centre 500 px away), then the right one (1100..1200)
    np.testing.assert_allclose(
        front["object_spatial"],
        [[-0.5, 0.1, -0.5, -0.1, -0.5, 0.0, 0.6, 0.4], [0.7, 0.0, 0.7, 0.0, 0.7, 0.0, 0.8, 0.4]],
        atol=1e-6,
    )
    x1, y2 = OBJECT_FIELDS.index("x1"), OBJECT_FIELDS.index("y2")
    np.testing.assert_allclose(front["object_features"][:, x1 : y2 + 1], [[-0.1, 0.3, 0.0, 0.5], [1.1, 0.2, 1.2, 0.6]],
                               atol=1e-6)
    np.testing.assert_array_equal(front["object_class"], [0, 0])
    side = features["tracks"]["right:b"]
    np.testing.assert_array_equal(side["boxes"], [[100, 100, 200, 300]])  # its own camera's pixels
    own_camera = pedestrian_features([0], [[100, 100, 200, 300]], [0], 1000, 500, 20.0)
    np.testing.assert_array_equal(side["pedestrian"], own_camera)
    np.testing.assert_allclose(side["object_spatial"][0], [-0.7, 0.0, -0.7, 0.0, -0.7, 0.0, 0.8, 0.4], atol=1e-6)
    unshifted = extract_video(stip_video(offsets=(0, 0)), config("stip"))["tracks"]["a"]
    assert not np.allclose(unshifted["object_spatial"], front["object_spatial"])


def test_geometry_canvas_matches_visual_mode(tmp_path):
    from stipgraph.cache.spatial import spatial_vector
    from stipgraph.datasets import stip, synth
    from stipgraph.extract.segmenters import GroundTruthSegmenter
    from stipgraph.extract.visual import select_objects

    root = synth.generate("stip", tmp_path / "stip", videos=1, seed=0, frames=30, write_videos=False)
    video = stip.read_video(root, stip.list_videos(root)[0])
    assert {t.attributes["camera"] for t in video.tracks} - {"front"}, "the sequence should have side-camera persons"
    features = extract_video(video, config("stip", max_objects=4))
    segmenter, compared = GroundTruthSegmenter(), 0
    for track in video.tracks:
        arrays = features["tracks"][track.track_id]
        offset = track.attributes["x_offset"]
        for row, (frame, box) in enumerate(zip(track.frames.tolist(), track.boxes)):
            ped_box = box + np.array([offset, 0, offset, 0], np.float32)
            objects = segmenter.segment(video, frame)
            chosen = select_objects(ped_box, track.track_id, objects, 4)
            start, stop = arrays["object_offsets"][row : row + 2]
            assert stop - start == len(chosen)
            if chosen:
                want = spatial_vector(ped_box, np.array([objects[i].box for i in chosen]), video.width, video.height)
                np.testing.assert_allclose(arrays["object_spatial"][start:stop], want, atol=1e-5)
                compared += len(chosen)
    assert compared > 0


def test_stip_context_leaves_out_annotation_process_arrays():
    video = stip_video()
    assert context_spec("stip").fields == ("n_persons",)
    before = context_features(video, context_spec("stip"))
    np.testing.assert_allclose(before[:, 0], [0.3, 0.0], rtol=1e-6)  # the three persons of frame 0, every camera
    changed = copy.deepcopy(video)
    changed.context = {"annotated": np.array([0, 1], np.int8), "segment": np.array([0, 7], np.int16)}
    np.testing.assert_array_equal(context_features(changed, context_spec("stip")), before)


def test_x_offset_that_is_not_a_number_is_an_input_error():
    video = stip_video()
    video.tracks[1].attributes["x_offset"] = "right"
    with pytest.raises(InputError, match="x_offset"):
        build_node_table(video)


def test_manifest_context_block_comes_first_and_a_dataset_without_any_is_refused(monkeypatch):
    manifest = {"context": {"binary": ["crosswalk"]}}
    monkeypatch.setattr(geometry, "load_manifest", lambda name: manifest)
    assert context_spec("pie").fields == ("crosswalk", "n_persons")
    monkeypatch.setattr(geometry, "load_manifest", lambda name: {})
    with pytest.raises(InputError, match="no context specification"):
        context_spec("another_dataset")


# ------------------------------------------------------------------------------ end to end


@pytest.mark.parametrize("dataset", ["stip", "pie"])
@pytest.mark.slow
def test_synthetic_geometry_features_train_and_evaluate(dataset, tmp_path):
    from stipgraph.datasets import synth
    from stipgraph.graphmodel.evaluation import evaluate
    from stipgraph.graphmodel.training import train
    from stipgraph.graphmodel.settings.config import EvalConfig

    root = synth.generate(dataset, tmp_path / dataset, videos=3, seed=0, frames=40, write_videos=False)
    cache = run_features(FeaturesConfig(dataset=dataset, root=root, out=tmp_path / "cache.h5", progress=False))
    with h5py.File(cache, "r") as handle:
        assert json.loads(handle.attrs["context_fields"]) == list(context_spec(dataset).fields)
        assert json.loads(handle.attrs["object_classes"]) == list(OBJECT_CLASSES)
        x1, x2 = OBJECT_FIELDS.index("x1"), OBJECT_FIELDS.index("x2")
        objects = np.concatenate([t["object_features"][:] for v in handle["videos"].values()
                                  for t in v["tracks"].values()])
        assert objects.shape[1] == len(OBJECT_FIELDS)
        for video in handle["videos"].values():
            assert video["context"].shape[1] == len(context_spec(dataset).fields)
            for track in video["tracks"].values():
                assert track["pedestrian"].shape[1] == len(PEDESTRIAN_FIELDS)
    if dataset == "stip":  # side-camera persons sit a whole image width off the front view
        assert ((objects[:, x1] >= 1.0) | (objects[:, x2] <= 0.0)).any()
    run_dir = tmp_path / "run"
    summary = train.run(train_config(cache=cache, out=run_dir, obs_frames=8, horizon_frames=8, stride_frames=4,
                                    epochs=2, batch_size=16, hidden_size=16, edge_dim=8, progress=False))
    assert summary["train_windows"] > 0 and summary["val_windows"] > 0
    result = evaluate.run(EvalConfig(cache=cache, checkpoint=run_dir, split="val", json_out=tmp_path / "eval.json"))
    assert result["samples"] == summary["val_windows"]
    assert 0.0 <= result["accuracy_mean"] <= 1.0
    assert json.loads((tmp_path / "eval.json").read_text())["split"] == "val"


# ------------------------------------------------------------------------------ memory


def _replicated_jaad_root(source: Path, dest: Path, copies: int) -> Path:
    """A JAAD root holding `copies` identical copies of the source's video_0001, all in train."""
    from stipgraph.datasets import jaad

    ids = [f"video_{i + 1:04d}" for i in range(copies)]
    for video_id in ids:
        for kind in ("annotations", "attributes", "traffic", "vehicle"):
            target = jaad.annotation_path(dest, kind, video_id)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(jaad.annotation_path(source, kind, "video_0001"), target)
    splits = dest / "split_ids" / "default"
    splits.mkdir(parents=True)
    (splits / "train.txt").write_text("".join(f"{v}\n" for v in ids), encoding="utf-8")
    return dest


def _traced_peak(root: Path, out: Path) -> int:
    tracemalloc.start()
    try:
        run_features(FeaturesConfig(dataset="jaad", root=root, out=out, progress=False))
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


@pytest.mark.slow
def test_extraction_peak_memory_does_not_grow_with_the_number_of_videos(tmp_path):
    from stipgraph.datasets import synth

    source = synth.generate("jaad", tmp_path / "source", videos=1, seed=1, frames=240, write_videos=False)
    small = _replicated_jaad_root(source, tmp_path / "x1", 2)
    large = _replicated_jaad_root(source, tmp_path / "x4", 8)
    _traced_peak(small, tmp_path / "warm.h5")  # first-call imports and caches
    peak_small = _traced_peak(small, tmp_path / "x1.h5")
    peak_large = _traced_peak(large, tmp_path / "x4.h5")
    assert peak_large < 1.5 * peak_small, f"4x videos: peak {peak_large / 2**20:.1f} MB vs {peak_small / 2**20:.1f} MB"
