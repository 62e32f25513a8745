"""Tests of the paper and benchmark protocols on hand-made tracks and on the real JAAD annotations."""

from __future__ import annotations

import numpy as np
import pytest

from stipgraph.datasets import jaad
from stipgraph.protocols import (
    TrackTargets,
    benchmark_windows,
    make_windows,
    paper_windows,
    targets_from_track,
)


def beh(cross, crossing=1, crossing_point_index=-1, name="t"):
    cross = np.asarray(cross, dtype=np.int8)
    return TrackTargets("v", name, "beh", len(cross), cross, crossing, crossing_point_index)


def test_paper_windows_slide_and_label():
    cross = [0] * 10 + [1] * 10
    windows = paper_windows([beh(cross)], obs_frames=5, horizon_frames=5, stride_frames=5)
    assert [w.start for w in windows] == [0, 5, 10]
    assert [w.label for w in windows] == [0, 1, 1]  # label = crossing at the last future frame
    assert [w.onset for w in windows] == [True, True, False]  # not crossing at last observed frame


def test_paper_windows_skip_unknown_labels_and_bystanders():
    cross = [0, 0, -1, 0, 0, 0, 0, 0]
    windows = paper_windows([beh(cross)], obs_frames=2, horizon_frames=2, stride_frames=1)
    assert [w.start for w in windows] == [3, 4]
    bystander = TrackTargets("v", "p", "ped", 50, None)
    assert paper_windows([bystander], 5, 5, 1) == []


def test_benchmark_cuts_at_crossing_point():
    track = beh([0] * 200, crossing=1, crossing_point_index=99)
    windows = benchmark_windows([track], "beh")
    # cut length 100: windows start at 100-16-60=24 .. 100-16-30=54, step 3
    assert [w.start for w in windows] == list(range(24, 55, 3))
    assert all(w.label == 1 for w in windows)
    assert [w.time_to_event for w in windows] == [100 - (s + 16) for s in range(24, 55, 3)]


def test_benchmark_without_crossing_point_drops_last_two_frames():
    windows = benchmark_windows([beh([0] * 100, crossing=0)], "beh")
    assert windows[0].start == 98 - 16 - 60
    assert all(w.label == 0 for w in windows)


def test_benchmark_subsets_and_minimum_length():
    short = beh([0] * 77, crossing=1)  # cut to 75 < 76
    bystander = TrackTargets("v", "p", "ped", 120, None)
    group = TrackTargets("v", "g", "people", 120, None)
    assert benchmark_windows([short], "beh") == []
    assert benchmark_windows([bystander, group], "beh") == []
    all_windows = benchmark_windows([bystander, group], "all")
    assert {w.track for w in all_windows} == {"p"} and all(w.label == 0 for w in all_windows)
    with pytest.raises(ValueError):
        make_windows([short], "other", 16, 1)


@pytest.fixture(scope="module")
def jaad_targets(jaad_root):
    splits = jaad.read_splits(jaad_root)
    targets: dict[str, list[TrackTargets]] = {"train": [], "val": []}
    for video_id, split in splits.items():
        video = jaad.read_video(jaad_root, video_id)
        targets[split].extend(targets_from_track(video_id, track) for track in video.tracks)
    return targets


@pytest.mark.slow
def test_benchmark_counts_on_default_jaad_train(jaad_targets):
    assert len(benchmark_windows(jaad_targets["train"], "beh")) == 2134
    assert len(benchmark_windows(jaad_targets["train"], "all")) == 8613


@pytest.mark.slow
def test_paper_windows_on_jaad_are_behaviour_tracks_only(jaad_targets):
    windows = paper_windows(jaad_targets["val"], 30, 30, 10)
    behaviour = {t.track for t in jaad_targets["val"] if t.kind == "beh"}
    assert windows and {w.track for w in windows} <= behaviour
    assert 0 < np.mean([w.onset for w in windows]) < 1
