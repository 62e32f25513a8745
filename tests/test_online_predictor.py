"""The online predictor against offline `eval`: fed the real JAAD val annotations frame by frame, it gives
at each window's last observed frame the probabilities `eval` scores for that window (within 1e-5), for the
recurrent graph model (its online step, eager and traced) and a model scored through the window buffer, and
on synthetic PIE and STIP with their objects and ego motion; tracks start, carry on across gaps within the
patience, and are dropped after it; calibration and refusals."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from support.online_runs import HORIZON, OBS, eval_probabilities, forecast_gap, stream_video, train_run

import stipgraph
from stipgraph.datasets import jaad, synth
from stipgraph.datasets.registry import get_reader
from stipgraph.errors import InputError
from stipgraph.extract.config import FeaturesConfig
from stipgraph.extract.run import run_features
from stipgraph.online import OnlinePredictor, Pedestrian
from stipgraph.render import frame_objects

torch.set_num_threads(1)
FOREVER = 10**6


@pytest.fixture(scope="module")
def graph_run(tiny_cache, tmp_path_factory):
    return train_run(tiny_cache, tmp_path_factory.mktemp("graph"))


def compare_with_eval(run_dir, cache_path, root, videos, **options):
    expected = eval_probabilities(run_dir, cache_path)
    assert expected
    worst, compared = 0.0, 0
    loaded = {}  # one predictor per frame size, reset between videos (an onnxruntime load exports the step)
    for video_id in videos:
        video = jaad.read_video(root, video_id)
        size = (video.width, video.height)
        if size not in loaded:
            loaded[size] = OnlinePredictor.load(run_dir, *size, patience=FOREVER, **options)
        predictor = loaded[size]
        found = stream_video(predictor, video)
        for (v, track, row), probabilities in expected.items():
            if v != video_id:
                continue
            forecast = found[(track, row)]
            assert forecast.complete
            worst = max(worst, float(np.abs(forecast.probabilities - probabilities).max()))
            compared += 1
    assert compared == len(expected)
    return worst, predictor


def val_videos(root):
    return sorted(video for video, split in jaad.read_splits(root).items() if split == "val")


@pytest.mark.parametrize("runtime", ["eager", "torchscript", "onnxruntime"])
@pytest.mark.slow
def test_graph_model_online_equals_eval(graph_run, tiny_cache, small_jaad_root, runtime):
    worst, predictor = compare_with_eval(graph_run, tiny_cache, small_jaad_root, val_videos(small_jaad_root),
                                         torchscript=runtime == "torchscript", onnxruntime=runtime == "onnxruntime")
    assert predictor.recurrent
    assert worst < 1e-5, worst


def test_one_runtime_at_a_time(graph_run):
    with pytest.raises(InputError, match="one of torchscript and onnxruntime"):
        OnlinePredictor.load(graph_run, 1920, 1080, torchscript=True, onnxruntime=True)


@pytest.mark.slow
def test_window_buffer_model_online_equals_eval(tiny_cache, small_jaad_root, tmp_path):
    run_dir = train_run(tiny_cache, tmp_path / "cnn", model="cnn1d")
    worst, predictor = compare_with_eval(run_dir, tiny_cache, small_jaad_root, val_videos(small_jaad_root))
    assert not predictor.recurrent
    assert worst < 1e-5, worst


@pytest.mark.parametrize("dataset, seed", [("pie", 2), ("stip", 2)])
@pytest.mark.slow
def test_geometry_online_equals_eval_with_objects_and_ego_motion(dataset, seed, tmp_path):
    """Synthetic PIE (traffic objects with their own motion, ego motion from OBD over a trailing window) and
    STIP (three cameras on one canvas): the objects and context the readers give, frame by frame."""
    root = synth.generate(dataset, tmp_path / "root", videos=4, seed=seed, frames=90, write_videos=False)
    cache = run_features(FeaturesConfig(dataset=dataset, root=root, out=tmp_path / "cache.h5", progress=False))
    run_dir = train_run(cache, tmp_path / "run")
    expected = eval_probabilities(run_dir, cache)
    assert expected
    reader, worst = get_reader(dataset), 0.0
    for video_id in sorted({video for video, _, _ in expected}):
        video = reader.read_video(root, video_id)
        predictor = OnlinePredictor.load(run_dir, video.width, video.height, patience=FOREVER, scene=video.scene)
        found, by_frame = {}, frame_objects(video)
        for frame in range(video.n_frames):
            pedestrians, objects, _ = by_frame.get(frame, ([], [], []))
            context = {name: values[frame] for name, values in video.context.items()}
            for track_id, forecast in predictor.update(frame, pedestrians, objects, context).items():
                found[(track_id, forecast.rows - 1)] = forecast
        worst = max(worst, forecast_gap(expected, found, video_id)[0])
    assert worst < 1e-5, worst


def test_partial_windows_then_complete_and_stride(graph_run, small_jaad_root):
    video = jaad.read_video(small_jaad_root, "video_0073")
    found = stream_video(OnlinePredictor.load(graph_run, video.width, video.height, patience=FOREVER), video)
    strided = stream_video(OnlinePredictor.load(graph_run, video.width, video.height, patience=FOREVER, stride=3),
                           video)
    for (track, row), forecast in found.items():
        assert forecast.complete == (row >= OBS - 1)
        assert forecast.probabilities.shape == (HORIZON,) and np.all((forecast.probabilities > 0)
                                                                     & (forecast.probabilities < 1))
        assert strided[(track, row)].complete == (row >= OBS - 1 and (row - OBS + 1) % 3 == 0)
        if strided[(track, row)].complete or row < 3:  # the same window read both ways
            assert np.abs(strided[(track, row)].probabilities - forecast.probabilities).max() < 1e-5


def test_tracks_start_carry_on_within_patience_and_are_dropped(graph_run):
    predictor = OnlinePredictor.load(graph_run, 1920, 1080, patience=2)
    box = [100.0, 200.0, 150.0, 320.0]
    assert predictor.update(0, [Pedestrian("a", box)])["a"].rows == 1
    assert predictor.update(1, [Pedestrian("a", box), Pedestrian("b", box)])["b"].rows == 1
    assert predictor.update(3, [Pedestrian("b", box)])["b"].rows == 2  # a unseen for 2 frames: kept
    assert set(predictor.tracks) == {"a", "b"}
    assert predictor.update(4, [Pedestrian("a", box)])["a"].rows == 3  # within the patience: carries on
    assert predictor.update(7, [Pedestrian("a", box)])["a"].rows == 4  # unseen for 2 frames: carries on
    assert set(predictor.tracks) == {"a"}  # b unseen for 4 frames: dropped
    assert predictor.update(8, [Pedestrian("b", box)])["b"].rows == 1  # starts again
    assert predictor.update(11, [Pedestrian("a", box)])["a"].rows == 1  # unseen for 3 frames: a new track
    assert predictor.update(12, []) == {}
    predictor.reset()
    assert predictor.tracks == {} and predictor.update(0, [Pedestrian("a", box)])["a"].rows == 1


def test_calibrated_probabilities_use_the_run_temperature(graph_run):
    temperature = json.loads((graph_run / "calibration.json").read_text())["temperature"]
    box = [100.0, 200.0, 150.0, 320.0]
    plain = OnlinePredictor.load(graph_run, 1920, 1080).update(0, [Pedestrian("a", box)])["a"]
    calibrated = OnlinePredictor.load(graph_run, 1920, 1080, calibrated=True).update(0, [Pedestrian("a", box)])["a"]
    assert np.allclose(calibrated.logits, plain.logits)
    assert np.allclose(calibrated.probabilities, 1 / (1 + np.exp(-plain.logits / temperature)))


def test_refusals(graph_run, tmp_path):
    predictor = OnlinePredictor.load(graph_run, 1920, 1080)
    box = [100.0, 200.0, 150.0, 320.0]
    predictor.update(5, [Pedestrian("a", box)])
    with pytest.raises(InputError, match="frame 5 does not come after frame 5"):
        predictor.update(5, [Pedestrian("a", box)])
    with pytest.raises(InputError, match="frame 6 pedestrian 'a'.*occurs twice"):
        predictor.update(6, [Pedestrian("a", box), Pedestrian("a", box)])
    with pytest.raises(InputError, match="x2 < x1"):
        predictor.update(7, [Pedestrian("a", [10, 10, 5, 20])])
    with pytest.raises(InputError, match="traffic_light is 'purple'"):
        predictor.update(8, [Pedestrian("a", box)], context={"traffic_light": "purple"})
    with pytest.raises(InputError, match="horizon 7 frames"):
        OnlinePredictor.load(graph_run, 1920, 1080, horizon=7)
    with pytest.raises(InputError, match="stride must be in 1..10"):
        OnlinePredictor.load(graph_run, 1920, 1080, stride=11)
    with pytest.raises(InputError, match="config.json"):
        OnlinePredictor.load(tmp_path, 1920, 1080)


def test_top_level_names_import_lazily():
    assert stipgraph.OnlinePredictor is OnlinePredictor and stipgraph.Pedestrian is Pedestrian
    with pytest.raises(AttributeError, match="no attribute 'NoSuchThing'"):
        _ = stipgraph.NoSuchThing


def test_the_readme_example_runs_as_written(graph_run):
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    (block,) = [code for code in re.findall(r"^```python\n(.*?)^```$", readme, re.MULTILINE | re.DOTALL)
                if "OnlinePredictor.load(" in code]
    code = block.replace('"out/demo/run_paper_h30"', repr(str(graph_run)))
    namespace: dict = {}
    exec(compile(code, "README.md", "exec"), namespace)
    forecast = namespace["forecasts"]["ped_3"]
    assert forecast.probabilities.shape == (HORIZON,) and forecast.complete
    assert np.all((forecast.probabilities > 0) & (forecast.probabilities < 1))
