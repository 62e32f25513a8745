"""The online predictor of a run trained with `--appearance orientation`, fed the real JAAD val annotations frame by
frame with each box's annotated orientation on `Pedestrian`: at each window's last observed frame, the
probabilities `eval` scores for that window (within 1e-5), for the recurrent graph step and for a model
scored through the window buffer; left out, the orientation is unknown (eval with the group hidden); bad
flags are one line that leaves the predictor as it was; export carries the wider pedestrian input."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from support.online_runs import eval_probabilities, forecast_gap, train_run

from stipgraph.cache.reader import open_cache
from stipgraph.datasets import jaad
from stipgraph.errors import InputError
from stipgraph.export import export
from stipgraph.online import OnlinePredictor, Pedestrian
from stipgraph.graphmodel.tasks.appearance import appearance_columns
from stipgraph.online.inputs import appearance_flags, orientation_flags, pedestrian_columns
from stipgraph.render import frame_objects

torch.set_num_threads(1)
FOREVER = 10**6


@pytest.fixture(scope="module")
def oriented_run(tiny_cache, tmp_path_factory):
    return train_run(tiny_cache, tmp_path_factory.mktemp("oriented"), appearance="orientation")


def worst_difference(run_dir, cache_path, root, given=True, hidden=False):
    expected = eval_probabilities(run_dir, cache_path, hidden=hidden)
    worst, compared, oriented = 0.0, 0, 0
    videos = sorted(video for video, split in jaad.read_splits(root).items() if split == "val")
    for video_id in videos:
        video = jaad.read_video(root, video_id)
        predictor = OnlinePredictor.load(run_dir, video.width, video.height, patience=FOREVER)
        predictor.reset(video.scene)
        by_frame, found = frame_objects(video), {}
        for frame in range(video.n_frames):
            pedestrians, _, _ = by_frame.get(frame, ([], [], []))
            if not given:
                pedestrians = [Pedestrian(p.track_id, p.box, p.occlusion) for p in pedestrians]
            oriented += sum(p.orientation is not None for p in pedestrians)
            context = {name: values[frame] for name, values in video.context.items()}
            for track_id, forecast in predictor.update(frame, pedestrians, context=context).items():
                found[(track_id, forecast.rows - 1)] = forecast
        gap, count = forecast_gap(expected, found, video_id)
        worst, compared = max(worst, gap), compared + count
    assert compared == len(expected) > 0
    assert oriented > 0 or not given
    return worst, predictor


def test_recurrent_step_with_orientation_equals_eval(oriented_run, tiny_cache, small_jaad_root):
    worst, predictor = worst_difference(oriented_run, tiny_cache, small_jaad_root)
    assert predictor.recurrent and predictor.appearance == ("orientation",)
    assert worst < 1e-5, worst


def test_orientation_left_out_is_unknown(oriented_run, tiny_cache, small_jaad_root):
    worst, _ = worst_difference(oriented_run, tiny_cache, small_jaad_root, given=False, hidden=True)
    assert worst < 1e-5, worst
    shown, _ = worst_difference(oriented_run, tiny_cache, small_jaad_root, given=False, hidden=False)
    assert shown > 1e-4  # eval with the flags known differs: the online step did read them when given


def test_window_buffer_with_orientation_equals_eval(tiny_cache, small_jaad_root, tmp_path):
    run_dir = train_run(tiny_cache, tmp_path / "gru", model="gru_boxes", appearance="orientation")
    worst, predictor = worst_difference(run_dir, tiny_cache, small_jaad_root)
    assert not predictor.recurrent
    assert worst < 1e-5, worst


def test_the_predictors_columns_are_the_runs_columns_of_the_same_flags():
    """`pedestrian_columns` (words and None from a table, every frame) equals `appearance_columns` of the flags
    as the cache holds them, for words, None, four flags and appearance mappings; a bad value names the pedestrian."""
    from stipgraph.cache.schema import APPEARANCE_FIELDS

    mapping = {name: index % 2 for index, name in enumerate(APPEARANCE_FIELDS)}
    pedestrians = [Pedestrian("a", (0, 0, 1, 1), orientation="left"), Pedestrian("b", (0, 0, 1, 1)),
                   Pedestrian("c", (0, 0, 1, 1), orientation=(0, 1, 0, 0), appearance=mapping),
                   Pedestrian("d", (0, 0, 1, 1), orientation="front", appearance=None)]
    for groups in (("orientation",), ("orientation", "appearance")):
        flags = [np.stack([orientation_flags(p.orientation, "r") for p in pedestrians])]
        if "appearance" in groups:
            flags.append(np.stack([appearance_flags(p.appearance, "r") for p in pedestrians]))
        np.testing.assert_array_equal(pedestrian_columns(pedestrians, groups, 3), appearance_columns(flags))
    assert pedestrian_columns([], ("orientation",), 3).shape == (0, 5)
    with pytest.raises(InputError, match="frame 3 pedestrian 'e'.*not one of front"):
        pedestrian_columns([*pedestrians, Pedestrian("e", (0, 0, 1, 1), orientation="up")], ("orientation",), 3)


def test_orientation_words_and_flags():
    assert orientation_flags("left", "r").tolist() == [0, 0, 1, 0]
    assert orientation_flags((1, 0, 0, 0), "r").tolist() == [1, 0, 0, 0]
    assert orientation_flags(None, "r").tolist() == [-1, -1, -1, -1]
    assert appearance_flags(None, "r").tolist() == [-1] * 20
    for bad, message in (("up", "not one of front, back, left, right"), ((1, 0, 0), "four 0/1 flags"),
                         ((2, 0, 0, 0), "pose_front is 2")):
        with pytest.raises(InputError, match=message):
            orientation_flags(bad, "r")
    with pytest.raises(InputError, match="lacks clothes_below_knee.*unknown names wings"):
        appearance_flags({"wings": 1}, "r")


def test_bad_orientation_is_one_line_and_moves_nothing(oriented_run):
    predictor = OnlinePredictor.load(oriented_run, 1920, 1080)
    box = [100.0, 200.0, 150.0, 320.0]
    first = predictor.update(0, [Pedestrian("a", box, orientation="front")])["a"]
    with pytest.raises(InputError, match="frame 1 pedestrian 'a'.*orientation 'sideways'"):
        predictor.update(1, [Pedestrian("a", box, orientation="sideways")])
    assert predictor.last_frame == 0 and predictor.tracks["a"].rows == 1
    again = OnlinePredictor.load(oriented_run, 1920, 1080)
    again.update(0, [Pedestrian("a", box, orientation="front")])
    np.testing.assert_array_equal(predictor.update(1, [Pedestrian("a", box, orientation="left")])["a"].logits,
                                  again.update(1, [Pedestrian("a", box, orientation="left")])["a"].logits)
    assert first.rows == 1


def test_export_carries_the_appearance_columns(oriented_run, tiny_cache, tmp_path):
    result = export(oriented_run, "torchscript", tmp_path / "step.pt")
    with open_cache(tiny_cache) as cache:
        dim = cache.pedestrian_dim
    assert result["appearance"] == "orientation"
    assert result["appearance_columns"] == ["pose_front", "pose_back", "pose_left", "pose_right",
                                            "orientation_known"]
    with np.load(result["example"]) as example:
        pedestrian = example["pedestrian"]
    assert pedestrian.shape[1] == dim + 5
    assert set(np.unique(pedestrian[:, dim:])) <= {0.0, 1.0}


def test_stream_benchmark_times_the_step_with_appearance_beside_without():
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "benchmarks" / "stream.py"
    args = [sys.executable, str(script), "--pedestrians", "2", "--recipe", "paper", "--hidden", "16", "--obs", "5",
            "--horizon", "4", "--steps", "3", "--warmup", "1", "--rounds", "1", "--variants", "eager", "torchscript",
            "--appearance", "orientation"]
    done = subprocess.run(args, capture_output=True, text=True, timeout=300, check=False,
                          env={**os.environ, "OMP_WAIT_POLICY": "PASSIVE"})
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    assert set(result["variants"]) == {"eager", "torchscript", "eager+orientation", "torchscript+orientation"}
    assert set(result["appearance_overhead"]) == {"eager+orientation", "torchscript+orientation"}
    assert result["appearance_overhead"]["eager+orientation"]["2"] > 0
    assert result["settings"]["appearance"] == "orientation"
