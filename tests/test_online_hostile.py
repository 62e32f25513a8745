"""The online predictor under hostile calls: every argument of `load`, `reset` and `update` is checked before
anything changes; a refused call is one InputError naming the argument and leaves the predictor as it was (a
stream with refused calls in it forecasts exactly as the same stream without them); boxes are taken as the
readers take them (clipped, left out when entirely outside); an empty frame is fine, in every runtime."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from support.online_runs import frame_inputs, train_run

from stipgraph.datasets import jaad
from stipgraph.errors import InputError
from stipgraph.online import FrameObject, OnlinePredictor, Pedestrian

torch.set_num_threads(1)
BOX = (100.0, 200.0, 150.0, 320.0)
FRAMES = 40


@pytest.fixture(scope="module")
def graph_run(tiny_cache, tmp_path_factory):
    return train_run(tiny_cache, tmp_path_factory.mktemp("hostile_graph"))


@pytest.fixture(scope="module")
def video(small_jaad_root):
    return jaad.read_video(small_jaad_root, "video_0073")


def stream(predictor, video, hostile=None):
    """Probabilities by (frame, track) over the first FRAMES frames; `hostile(predictor, frame, pedestrians,
    context)` makes refused calls before each frame's real one."""
    predictor.reset(video.scene)
    found = {}
    for frame in range(FRAMES):
        pedestrians, context = frame_inputs(video, frame)
        if hostile is not None:
            hostile(predictor, frame, pedestrians, context)
        for track_id, forecast in predictor.update(frame, pedestrians, context=context).items():
            found[(frame, track_id)] = (forecast.probabilities, forecast.rows, forecast.complete)
    return found


def refused(call, match):
    with pytest.raises(InputError, match=match) as caught:
        call()
    assert "\n" not in str(caught.value)


def hostile_calls(predictor, frame, pedestrians, context):
    """Calls that must all be refused, and change nothing, at every frame of the stream."""
    nan_box = Pedestrian("intruder", (1.0, math.nan, 5.0, 9.0))
    refused(lambda: predictor.update(frame, pedestrians + [nan_box], context=context), "intruder.*finite")
    refused(lambda: predictor.update(frame, pedestrians, context={**context, "trafic_light": 1}), "'trafic_light'")
    refused(lambda: predictor.update(frame, pedestrians, context={**context, "traffic_light": 9}), "traffic_light")
    refused(lambda: predictor.update(frame, pedestrians, context={**context, "ped_sign": 2}), "ped_sign")
    refused(lambda: predictor.update(frame, pedestrians + [("x", BOX)]), r"pedestrians\[\d+\] is a tuple")
    refused(lambda: predictor.update(frame, pedestrians, objects=[FrameObject("car", BOX)]), "object kind 'car'")
    twice = [FrameObject("vehicle", BOX, track_id="v"), FrameObject("vehicle", BOX, track_id="v")]
    refused(lambda: predictor.update(frame, pedestrians, objects=twice), "object v: track id occurs twice")
    refused(lambda: predictor.update(float(frame), pedestrians), "frame is")
    refused(lambda: predictor.update(math.nan, pedestrians), "frame is nan")
    refused(lambda: predictor.update(str(frame), pedestrians), "frame is '")
    refused(lambda: predictor.update(10**30, pedestrians), "frame is 1000")
    refused(lambda: predictor.update(frame, pedestrians, context=[1, 2]), "context is a list")
    if frame:
        refused(lambda: predictor.update(frame - 1, pedestrians), "does not come after")
    refused(lambda: predictor.reset(scene={"road_type": "motorway"}), "road_type")
    refused(lambda: predictor.reset(scene={"raod_type": 0}), "'raod_type'")


@pytest.mark.parametrize("runtime", ["eager", pytest.param("onnxruntime", marks=pytest.mark.slow)])
def test_a_stream_with_refused_calls_forecasts_exactly_as_without(graph_run, video, runtime):
    options = {"onnxruntime": runtime == "onnxruntime"}
    plain = stream(OnlinePredictor.load(graph_run, video.width, video.height, **options), video)
    hostile = stream(OnlinePredictor.load(graph_run, video.width, video.height, **options), video, hostile_calls)
    assert plain and plain.keys() == hostile.keys()
    for key, (probabilities, rows, complete) in plain.items():
        assert np.array_equal(hostile[key][0], probabilities), key  # to 0, not within a tolerance
        assert hostile[key][1:] == (rows, complete)


def test_a_refused_frame_leaves_the_tracks_that_came_before_it(graph_run):
    """update(10, [a, b]) where b's box holds a NaN: a's box must not enter a's history."""
    good = OnlinePredictor.load(graph_run, 1920, 1080)
    retried = OnlinePredictor.load(graph_run, 1920, 1080)
    a, b = Pedestrian("a", BOX), Pedestrian("b", (300.0, 200.0, 350.0, 320.0))
    for predictor in (good, retried):
        for frame in range(10):
            predictor.update(frame, [a, b])
    refused(lambda: retried.update(10, [a, Pedestrian("b", (300.0, math.nan, 350.0, 320.0))]),
            "frame 10 pedestrian 'b'")
    assert retried.last_frame == 9 and {k: v.rows for k, v in retried.tracks.items()} == {"a": 10, "b": 10}
    for frame in (10, 11):
        expected, found = good.update(frame, [a, b]), retried.update(frame, [a, b])
        for track in ("a", "b"):
            assert np.array_equal(found[track].probabilities, expected[track].probabilities)
            assert found[track].rows == expected[track].rows == frame + 1


@pytest.mark.parametrize("size, match", [
    ({"width": 0, "height": 0}, "width is 0"),
    ({"width": -1920, "height": 1080}, "width is -1920"),
    ({"width": 1920.5, "height": 1080}, "width is 1920.5"),
    ({"width": 1920, "height": True}, "height is True"),
    ({"width": 1920, "height": 1080, "fps": math.nan}, "fps is nan"),
    ({"width": 1920, "height": 1080, "fps": 0}, "fps is 0.*reports 0 fps"),
    ({"width": 1920, "height": 1080, "fps": -30}, "fps is -30"),
    ({"width": 1920, "height": 1080, "fps": math.inf}, "fps is inf"),
    ({"width": 1920, "height": 1080, "fps": "30"}, "fps is '30'"),
    ({"width": 1920, "height": 1080, "patience": -1}, "patience is -1"),
    ({"width": 1920, "height": 1080, "patience": 2.5}, "patience is 2.5"),
    ({"width": 1920, "height": 1080, "stride": "2"}, "stride is '2'"),
    ({"width": 1920, "height": 1080, "horizon": 1.5}, "horizon is 1.5"),
])
def test_load_refuses_sizes_rates_and_options_that_cannot_be_used(graph_run, size, match):
    refused(lambda: OnlinePredictor.load(graph_run, **size), match)


def test_boxes_are_taken_as_the_readers_take_them(graph_run):
    """Clipped to the image; entirely outside (a side under a pixel once clipped): left out, with no forecast
    and no effect, as the reader leaves such a box out."""
    plain = OnlinePredictor.load(graph_run, 1920, 1080)
    outside = OnlinePredictor.load(graph_run, 1920, 1080)
    for frame in range(12):
        pedestrians = [Pedestrian("a", BOX)]
        expected = plain.update(frame, pedestrians, objects=[FrameObject("vehicle", (500, 500, 700, 600), "v")])
        ghosts = [Pedestrian("ghost", (-500.0, 100.0, -400.0, 300.0)), Pedestrian("edge", (1920.0, 5, 2000.0, 50))]
        objects = [FrameObject("vehicle", (500, 500, 700, 600), "v"), FrameObject("vehicle", (5000, 10, 5100, 90), "w")]
        found = outside.update(frame, pedestrians + ghosts, objects=objects)
        assert set(found) == {"a"}
        assert np.array_equal(found["a"].probabilities, expected["a"].probabilities)
    assert set(outside.tracks) == {"a"}
    partly = OnlinePredictor.load(graph_run, 1920, 1080).update(0, [Pedestrian("a", (-50.0, 100.0, 20.0, 300.0))])
    clipped = OnlinePredictor.load(graph_run, 1920, 1080).update(0, [Pedestrian("a", (0.0, 100.0, 20.0, 300.0))])
    assert np.array_equal(partly["a"].probabilities, clipped["a"].probabilities)
    tiny = OnlinePredictor.load(graph_run, 1920, 1080).update(0, [Pedestrian("a", (10.0, 10.0, 10.5, 10.5))])
    assert set(tiny) == {"a"}  # small but inside: kept, as the readers keep it


def empty_frames_are_fine(predictor):
    """A frame with no pedestrians, or none left once boxes outside the image are left out: no forecasts."""
    assert predictor.update(0, []) == {}
    assert predictor.update(1, [Pedestrian("gone", (-90.0, 0.0, -10.0, 50.0))]) == {}
    forecast = predictor.update(2, [Pedestrian("a", BOX)])["a"]
    assert forecast.rows == 1 and np.all((forecast.probabilities > 0) & (forecast.probabilities < 1))
    assert predictor.update(3, ()) == {}


@pytest.mark.parametrize("runtime", ["eager", "torchscript"])
def test_empty_frames_are_fine(graph_run, runtime):
    empty_frames_are_fine(OnlinePredictor.load(graph_run, 1920, 1080, torchscript=runtime == "torchscript"))


@pytest.mark.slow
def test_onnxruntime_takes_empty_frames_and_its_step_an_empty_batch_without_the_runtime(graph_run):
    """onnxruntime aborts the process on a batch of no pedestrians: the step answers it itself."""
    predictor = OnlinePredictor.load(graph_run, 1920, 1080, onnxruntime=True)
    empty_frames_are_fine(predictor)
    step = predictor.step
    inputs = step.example_inputs(0, 2)
    found = predictor._run_step(*inputs.values())
    assert tuple(found[0].shape) == (0, predictor.run.horizon)
    with torch.inference_mode():
        one = step(*step.example_inputs(1, 2).values())
    assert len(found) == len(one)
    for empty, full in zip(found, one):
        assert empty.dtype == full.dtype and tuple(empty.shape[1:]) == tuple(full.shape[1:])
