"""The 8-d spatial vector against hand-computed values."""

from __future__ import annotations

import numpy as np
import pytest

from stipgraph.cache.spatial import SPATIAL_FIELDS, spatial_vector


def test_fields_name_eight_columns_in_paper_order():
    assert SPATIAL_FIELDS == ("dx_min", "dy_min", "dx_max", "dy_max", "dx_c", "dy_c", "union_w", "union_h")


def test_hand_computed_vector():
    # pedestrian 100..300 x 200..600, object 250..500 x 100..400 in a 1000 x 800 image
    vector = spatial_vector(np.array([100, 200, 300, 600]), np.array([[250, 100, 500, 400]]), 1000, 800)
    expected = [
        (250 - 100) / 1000,  # dx_min
        (100 - 200) / 800,  # dy_min
        (500 - 300) / 1000,  # dx_max
        (400 - 600) / 800,  # dy_max
        (375 - 200) / 1000,  # dx_c: centres x 375 and 200
        (250 - 400) / 800,  # dy_c: centres y 250 and 400
        (500 - 100) / 1000,  # union width 100..500
        (600 - 100) / 800,  # union height 100..600
    ]
    assert vector.shape == (1, 8) and vector.dtype == np.float32
    np.testing.assert_allclose(vector[0], expected, rtol=1e-6)


def test_object_inside_pedestrian_has_pedestrian_as_union():
    vector = spatial_vector(np.array([0, 0, 100, 200]), np.array([[10, 20, 30, 40]]), 200, 400)
    np.testing.assert_allclose(vector[0], [0.05, 0.05, -0.35, -0.4, -0.15, -0.175, 0.5, 0.5], rtol=1e-6)


def test_swapping_pedestrian_and_object_negates_offsets_and_keeps_union():
    rng = np.random.default_rng(0)
    corners = rng.uniform(0, 500, size=(20, 2, 2))
    boxes = np.concatenate([corners.min(axis=1), corners.max(axis=1)], axis=1)  # (20, 4)
    ped, obj = boxes[:10], boxes[10:]
    forward = spatial_vector(ped, obj, 640, 480)
    backward = spatial_vector(obj, ped, 640, 480)
    np.testing.assert_allclose(forward[:, :6], -backward[:, :6], atol=1e-6)
    np.testing.assert_allclose(forward[:, 6:], backward[:, 6:], atol=1e-6)


def test_one_pedestrian_box_broadcasts_over_objects():
    ped = np.array([50.0, 60.0, 90.0, 200.0])
    objects = np.array([[0, 0, 10, 10], [100, 100, 300, 250], [60, 70, 80, 90]], dtype=np.float64)
    shared = spatial_vector(ped, objects, 400, 300)
    rowwise = np.concatenate([spatial_vector(ped, o[None], 400, 300) for o in objects])
    np.testing.assert_array_equal(shared, rowwise)
    np.testing.assert_array_equal(shared, spatial_vector(np.tile(ped, (3, 1)), objects, 400, 300))


def test_no_objects_gives_empty_rows():
    assert spatial_vector(np.array([0, 0, 1, 1]), np.zeros((0, 4)), 10, 10).shape == (0, 8)


@pytest.mark.parametrize("width, height", [(1920, 1080), (1280, 720)])
def test_normalised_by_image_size(width, height):
    ped, obj = np.array([0, 0, 10, 10]), np.array([[width - 10, height - 10, width, height]])
    vector = spatial_vector(ped, obj, width, height)[0]
    assert vector[6] == pytest.approx(1.0) and vector[7] == pytest.approx(1.0)
    assert vector[0] == pytest.approx((width - 10) / width)
