"""Union boxes, union-box mask images, frame context images and pedestrian crops, against hand-computed pixels."""

from __future__ import annotations

import numpy as np

from stipgraph.extract.masks import (
    box_mask,
    context_mask_image,
    pedestrian_crop,
    pixel_bounds,
    tight_mask,
    union_box,
    union_mask_image,
)


def test_pixel_bounds_cover_touched_pixels():
    assert pixel_bounds([1.0, 2.0, 3.0, 5.0]) == (1, 2, 3, 5)
    assert pixel_bounds([1.5, 2.2, 2.5, 4.9]) == (1, 2, 3, 5)
    assert pixel_bounds([4.0, 4.0, 4.0, 4.0]) == (4, 4, 5, 5)  # a degenerate box keeps one pixel


def test_box_mask_and_tight_mask_round_trip():
    mask, origin = box_mask([2, 1, 5, 3])
    assert origin == (2, 1) and mask.shape == (2, 3) and mask.all()
    full = np.zeros((6, 8), bool)
    full[1:3, 2:5] = True
    crop, tight_origin, box = tight_mask(full)
    assert tight_origin == (2, 1)
    np.testing.assert_array_equal(crop, mask)
    np.testing.assert_array_equal(box, [2, 1, 5, 3])
    assert tight_mask(np.zeros((3, 3), bool)) is None


def test_union_box():
    np.testing.assert_array_equal(union_box([10, 20, 30, 40], [0, 25, 15, 60]), [0, 20, 30, 60])


def test_union_mask_image_is_the_object_inside_the_union_box():
    ped = np.array([0, 0, 2, 4])  # 2 x 4 pixels at the left
    obj = np.array([2, 2, 4, 4])  # 2 x 2 pixels, bottom right
    mask, origin = box_mask(obj)
    image = union_mask_image(ped, obj, mask, origin, size=4)  # union 4 x 4: no resize
    expected = np.zeros((4, 4), np.uint8)
    expected[2:4, 2:4] = 255
    assert image.shape == (4, 4, 3) and image.dtype == np.uint8
    for channel in range(3):
        np.testing.assert_array_equal(image[:, :, channel], expected)


def test_union_mask_image_area_averages_when_shrinking():
    ped = np.array([0, 0, 4, 4])
    full = np.zeros((4, 4), bool)
    full[0:2, 0:2] = True  # one full 2x2 block
    full[2, 3] = True  # one pixel of the bottom-right block
    mask, origin, box = tight_mask(full)
    image = union_mask_image(ped, box, mask, origin, size=2)[:, :, 0]
    np.testing.assert_array_equal(image, [[255, 0], [0, 64]])  # 255 * 1/4 rounds to 64


def test_union_mask_image_enlarges_by_repetition():
    ped = np.array([0, 0, 1, 2])
    mask, origin = box_mask([1, 0, 2, 1])
    image = union_mask_image(ped, [1, 0, 2, 1], mask, origin, size=4)[:, :, 0]  # union 2 x 2 -> 4 x 4
    expected = np.zeros((4, 4), np.uint8)
    expected[0:2, 2:4] = 255
    np.testing.assert_array_equal(image, expected)


def test_masks_at_negative_x_land_on_a_wider_canvas():
    left_mask, left_origin = box_mask([-4, 0, -2, 2])  # a side-view object shifted one width left
    front_mask, front_origin = box_mask([0, 0, 2, 2])
    canvas = np.array([-4, 0, 4, 2])  # 8 x 2 pixels: left view then front view
    image = context_mask_image([(left_mask, left_origin), (front_mask, front_origin)], canvas, size=8)
    # 8 x 2 -> 8 x 8: every row repeated 4 times
    np.testing.assert_array_equal(image[0, :, 0], [255, 255, 0, 0, 255, 255, 0, 0])
    assert (image[:, :, 0] == image[:1, :, 0]).all()


def test_context_mask_image_is_the_union_of_all_masks():
    masks = [box_mask([0, 0, 2, 2]), box_mask([1, 1, 3, 3]), box_mask([3, 3, 6, 6])]  # last one partly outside
    image = context_mask_image(masks, np.array([0, 0, 4, 4]), size=4)[:, :, 0]
    expected = np.zeros((4, 4), np.uint8)
    expected[0:2, 0:2] = expected[1:3, 1:3] = 255
    expected[3, 3] = 255
    np.testing.assert_array_equal(image, expected)
    assert context_mask_image([], np.array([0, 0, 4, 4]), size=2).max() == 0


def test_pedestrian_crop_adds_a_margin_and_clips():
    frame = np.zeros((20, 20, 3), np.uint8)
    frame[:, :, 0] = np.arange(20, dtype=np.uint8)[None, :]  # red = column
    frame[:, :, 1] = np.arange(20, dtype=np.uint8)[:, None]  # green = row
    crop = pedestrian_crop(frame, [5, 5, 15, 15], size=12, margin=0.1)  # 10 x 10 grown by 1 -> 4..16
    assert crop.shape == (12, 12, 3)
    np.testing.assert_array_equal(crop[0, :, 0], np.arange(4, 16))
    np.testing.assert_array_equal(crop[:, 0, 1], np.arange(4, 16))
    clipped = pedestrian_crop(frame, [0, 10, 8, 20], size=9, margin=0.125)  # 8 x 10 grown 1, 1.25 -> clipped
    # grown to x -1..9, y 8.75..21.25; clipped to columns 0..8, rows 8..19 (12 rows -> 9)
    np.testing.assert_array_equal(clipped[0, :, 0], np.arange(0, 9))
    assert 8 <= clipped[0, 0, 1] < 9.5 and 18.5 < clipped[-1, 0, 1] <= 19


def test_pedestrian_crop_of_a_degenerate_box_is_one_pixel_stretched():
    frame = np.zeros((10, 10, 3), np.uint8)
    frame[3, 4] = (200, 100, 50)
    crop = pedestrian_crop(frame, [4, 3, 4, 3], size=5)
    assert crop.shape == (5, 5, 3)
    assert (crop.reshape(-1, 3) == (200, 100, 50)).all()
