"""Objects of interest: ground-truth box masks, RLE decoding, STIP instance files, Mask R-CNN mapping and weights."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stipgraph.datasets import stip_masks
from stipgraph.datasets.manifest import load_manifest
from stipgraph.datasets.records import Track, Video
from stipgraph.errors import InputError
from stipgraph.extract.geometry import OBJECT_CLASSES
from stipgraph.extract.segmenters import (
    CLASS_GROUP,
    CLASSES,
    COCO_TO_CLASS,
    CROSSWALK,
    MAPILLARY_TO_CLASS,
    MASKRCNN_FILE,
    PERSON,
    ROAD_USER,
    SIGN,
    TRAFFIC_LIGHT,
    VEHICLE,
    GroundTruthSegmenter,
    MaskRCNNSegmenter,
    StipInstanceSegmenter,
    load_maskrcnn_segmenter,
    load_segmenter,
    objects_from_detections,
)

torch.set_num_threads(1)


def track(track_id: str, kind: str, frames: list[int], boxes: list[list[float]]) -> Track:
    return Track(
        track_id=track_id,
        kind=kind,
        frames=np.asarray(frames, np.int32),
        boxes=np.asarray(boxes, np.float32),
        occlusion=np.zeros(len(frames), np.int8),
    )


def tiny_video(video_id: str = "v1") -> Video:
    return Video(
        video_id=video_id,
        n_frames=4,
        width=16,
        height=12,
        fps=30.0,
        tracks=[
            track("0_1_2b", "beh", [0, 1, 2], [[1, 1, 4, 8], [2, 1, 5, 8], [3, 1, 6, 8]]),
            track("0_1_3", "ped", [1, 2], [[8, 2, 10.5, 9], [8, 2, 11, 9]]),
        ],
        objects=[track("car1", "vehicle", [2, 3], [[10, 6, 16, 12], [11, 6, 16, 12]])],
    )


def test_class_ids_extend_geometry_mode():
    assert CLASSES[: len(OBJECT_CLASSES)] == OBJECT_CLASSES
    assert (PERSON, VEHICLE, TRAFFIC_LIGHT, SIGN, CROSSWALK, ROAD_USER) == (0, 1, 2, 3, 4, 6)
    assert set(CLASS_GROUP) == set(CLASSES)
    assert set(CLASS_GROUP.values()) == {"person", "vehicle", "road_user", "environment"}


def test_coco_table():
    names = {1: "person", 2: "bicycle", 3: "car", 4: "motorcycle", 6: "bus", 7: "train", 8: "truck", 10: "traffic light", 13: "stop sign"}
    from torchvision.models.detection import MaskRCNN_ResNet50_FPN_Weights

    categories = MaskRCNN_ResNet50_FPN_Weights.COCO_V1.meta["categories"]
    assert {i: categories[i] for i in COCO_TO_CLASS} == names
    assert [CLASS_GROUP[CLASSES[COCO_TO_CLASS[i]]] for i in (1, 3, 10, 13)] == ["person", "vehicle", "environment", "environment"]


def test_mapillary_table():
    assert MAPILLARY_TO_CLASS[4] == PERSON
    assert {MAPILLARY_TO_CLASS[i] for i in (5, 6, 7)} == {ROAD_USER}
    assert {MAPILLARY_TO_CLASS[i] for i in range(28, 38)} == {VEHICLE}
    assert MAPILLARY_TO_CLASS[3] == MAPILLARY_TO_CLASS[8] == CROSSWALK
    assert MAPILLARY_TO_CLASS[24] == TRAFFIC_LIGHT
    assert 0 not in MAPILLARY_TO_CLASS and len(MAPILLARY_TO_CLASS) == 17


def test_gt_masks_are_filled_boxes_in_reader_order():
    video = tiny_video()
    segmenter = GroundTruthSegmenter()
    objects = segmenter.segment(video, 2, None)
    assert [(o.track_id, o.class_id) for o in objects] == [("0_1_2b", PERSON), ("0_1_3", PERSON), ("car1", VEHICLE)]
    ped = objects[1]
    np.testing.assert_array_equal(ped.box, [8, 2, 11, 9])
    full = ped.full_mask(video.width, video.height)
    expected = np.zeros((12, 16), bool)
    expected[2:9, 8:11] = True
    np.testing.assert_array_equal(full, expected)
    fractional = segmenter.segment(video, 1, None)[1]  # x2 = 10.5 touches column 10
    assert fractional.mask.shape == (7, 3) and fractional.origin == (8, 2)
    assert segmenter.segment(video, 7, None) == []
    only_vehicles = GroundTruthSegmenter(classes=[VEHICLE])
    assert [o.track_id for o in only_vehicles.segment(video, 2, None)] == ["car1"]
    assert only_vehicles.identity == "gt-boxes/classes=1"


def write_instances(path, per_class: dict[int, list[dict]], n_classes: int = 38) -> None:
    array = np.empty(n_classes, dtype=object)
    for index in range(n_classes):
        array[index] = per_class.get(index, [])
    np.save(path, array, allow_pickle=True)


def stip_video(seq: str) -> Video:
    return Video(video_id=seq, n_frames=10, width=4, height=3, fps=20.0, tracks=[])


def test_stip_instances_decode_hand_made_rle(tmp_path):
    video = stip_video("seq")
    folder = tmp_path / "seq" / "instances" / "seq_idx00.mkv" / "00:00--00:10"
    folder.mkdir(parents=True)
    car = np.zeros((3, 4), bool)
    car[0, 1] = car[1, 1] = car[2, 3] = True
    # column-major: col0 000, col1 110, col2 000, col3 001 -> 3 zeros, 2 ones, 6 zeros, 1 one
    car_rle = {"size": [3, 4], "counts": [3, 2, 6, 1]}
    light = np.zeros((3, 4), bool)
    light[0:2, 3] = True  # 9 zeros, 2 ones, 1 zero
    light_rle = {"size": [3, 4], "counts": stip_masks.rle_to_string([9, 2, 1])}  # compressed text counts
    sky_rle = {"size": [3, 4], "counts": [0, 12]}  # class 2 (ground animal): not an object of interest
    empty_person = {"size": [3, 4], "counts": [12]}
    write_instances(folder / "0000000003_segm.npy", {31: [car_rle], 24: [light_rle], 2: [sky_rle], 4: [empty_person]})
    segmenter = load_segmenter("stip", stip_root=tmp_path)
    assert segmenter.frames_with_instances(video) == [2]  # file 3 is 1-based
    objects = segmenter.segment(video, 2, None)
    assert [o.class_id for o in objects] == [TRAFFIC_LIGHT, VEHICLE]  # Mapillary order; empty person dropped
    np.testing.assert_array_equal(objects[1].full_mask(4, 3), car)
    np.testing.assert_array_equal(objects[1].box, [1, 0, 4, 3])
    np.testing.assert_array_equal(objects[0].full_mask(4, 3), light)
    assert segmenter.segment(video, 0, None) == []
    assert StipInstanceSegmenter(tmp_path, classes=[PERSON]).segment(video, 2, None) == []
    write_instances(folder / "4_segm.npy", {31: [{"size": [2, 2], "counts": [4]}]})
    with pytest.raises(InputError, match="2x2, the video is 4x3"):
        StipInstanceSegmenter(tmp_path).segment(video, 3, None)
    write_instances(folder / "5_segm.npy", {31: [{"size": [3, 4], "counts": [5, 3]}]})
    with pytest.raises(InputError, match="sum to 8"):
        StipInstanceSegmenter(tmp_path).segment(video, 4, None)


def test_stip_table_agrees_with_the_manifest_groups():
    groups = load_manifest("stip")["object_groups"]
    for group, members in groups.items():
        for mapillary_id in members:
            got = CLASS_GROUP[CLASSES[MAPILLARY_TO_CLASS[mapillary_id]]]
            assert got == ("person" if group == "pedestrian" else group), mapillary_id
    assert sorted(MAPILLARY_TO_CLASS) == sorted(m for members in groups.values() for m in members)


def test_gt_boxes_move_by_their_x_offset():
    video = tiny_video()
    video.tracks[1].attributes = {"camera": "left", "x_offset": -16}
    moved = {o.track_id: o for o in GroundTruthSegmenter().segment(video, 2, None)}["0_1_3"]
    np.testing.assert_array_equal(moved.box, [-8, 2, -5, 9])
    assert moved.origin == (-8, 2)


def test_detections_to_objects():
    masks = np.zeros((4, 6, 8), np.float32)
    masks[0, 1:3, 2:5] = 0.9  # car, kept
    masks[1, 0:2, 0:2] = 0.9  # car below the score threshold
    masks[2, 3:5, 6:8] = 0.4  # person with a mask below the mask threshold: empty, dropped
    masks[3, 0:6, 0:1] = 0.8  # airplane: not an object of interest
    objects = objects_from_detections(
        labels=np.array([3, 3, 1, 5]), scores=np.array([0.9, 0.3, 0.8, 0.99]), masks=masks,
        score_threshold=0.5, mask_threshold=0.5, classes=range(len(CLASSES)),
    )
    assert len(objects) == 1
    assert objects[0].class_id == VEHICLE and objects[0].score == pytest.approx(0.9)
    np.testing.assert_array_equal(objects[0].box, [2, 1, 5, 3])


def test_maskrcnn_missing_weights_name_the_file(tmp_path):
    before = torch.hub.get_dir()
    torch.hub.set_dir(str(tmp_path / "hub"))
    try:
        with pytest.raises(InputError) as error:
            load_maskrcnn_segmenter()
    finally:
        torch.hub.set_dir(before)
    assert str(tmp_path / "hub" / "checkpoints" / MASKRCNN_FILE) in str(error.value)
    assert "nothing is downloaded" in str(error.value)


def test_maskrcnn_wrong_weights_file(tmp_path):
    bad = tmp_path / "bad.pth"
    torch.save({"backbone.body.conv1.weight": torch.zeros(1)}, bad)
    with pytest.raises(InputError, match="not a COCO Mask R-CNN"):
        load_maskrcnn_segmenter(bad, min_size=32, max_size=32)


def test_maskrcnn_with_random_weights_on_a_tiny_frame():
    from torchvision.models.detection import maskrcnn_resnet50_fpn

    with torch.random.fork_rng():
        torch.manual_seed(0)
        model = maskrcnn_resnet50_fpn(
            weights=None, weights_backbone=None, num_classes=91, min_size=48, max_size=64,
            box_score_thresh=0.05, box_detections_per_img=30,
        )
        with torch.no_grad():  # random weights, but every box classified as a car
            model.roi_heads.box_predictor.cls_score.bias.zero_()[3] = 10.0
    segmenter = MaskRCNNSegmenter(model, "maskrcnn/random", score_threshold=0.0, mask_threshold=0.5)
    assert all(not p.requires_grad for p in model.parameters()) and not model.training
    rgb = np.random.default_rng(0).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    objects = segmenter.segment(tiny_video(), 0, rgb)
    assert objects
    for obj in objects:
        assert obj.class_id == VEHICLE
        assert obj.mask.dtype == bool and obj.mask.any()
        x1, y1, x2, y2 = obj.box
        assert 0 <= x1 < x2 <= 64 and 0 <= y1 < y2 <= 48
        assert obj.mask.shape == (y2 - y1, x2 - x1)


def test_unknown_segmenter_and_class():
    with pytest.raises(InputError, match="unknown segmenter"):
        load_segmenter("yolo")
    with pytest.raises(InputError, match="unknown object class"):
        GroundTruthSegmenter(classes=[9])
    with pytest.raises(InputError, match="stip_root"):
        load_segmenter("stip")
