"""The online predictor in visual mode: a synthetic JAAD video, a visual cache made with the `random`
encoders, a tiny graph run; fed the decoded frames and the annotated boxes, the predictor rebuilds the
encoders from the identities the cache records and gives eval's probabilities for every val window."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from support.online_runs import eval_probabilities, forecast_gap, frame_inputs

from stipgraph.cli import main
from stipgraph.datasets import jaad, synth
from stipgraph.errors import InputError
from stipgraph.extract.video import iter_frames
from stipgraph.graphmodel.training import train
from stipgraph.graphmodel.settings.options import train_config
from stipgraph.online import OnlinePredictor

torch.set_num_threads(1)
FRAMES, WIDTH, HEIGHT, SIZE, MAX_OBJECTS, OBS, HORIZON = 24, 160, 96, 64, 2, 6, 3


@pytest.fixture(scope="module")
def visual_run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("online_visual")
    root = synth.generate("jaad", folder / "root", videos=3, seed=0, frames=FRAMES, width=WIDTH, height=HEIGHT)
    cache = folder / "cache.h5"
    result = CliRunner().invoke(main, [str(a) for a in (
        "features", "--dataset", "jaad", "--root", root, "--out", cache, "--mode", "visual", "--max-objects",
        MAX_OBJECTS, "--no-progress", "--encoder", "random", "--input-size", SIZE)])
    assert result.exit_code == 0, (result.output, result.exception)
    run_dir = folder / "run"
    train.run(train_config(cache=cache, out=run_dir, obs_frames=OBS, horizon_frames=HORIZON, epochs=1, batch_size=8,
                           hidden_size=16, edge_dim=8, num_threads=1, progress=False, stride_frames=2))
    return root, cache, run_dir


@pytest.mark.slow
def test_visual_online_equals_eval(visual_run):
    root, cache, run_dir = visual_run
    expected = eval_probabilities(run_dir, cache)
    assert expected
    worst, compared = 0.0, 0
    for video_id in sorted({video for video, _, _ in expected}):
        video = jaad.read_video(root, video_id)
        predictor = OnlinePredictor.load(run_dir, video.width, video.height, patience=10**6)
        predictor.reset(video.scene)
        found = {}
        for frame, rgb in iter_frames(jaad.video_path(root, video_id), range(video.n_frames)):
            pedestrians, context = frame_inputs(video, frame)
            for track_id, forecast in predictor.update(frame, pedestrians, context=context, image=rgb).items():
                found[(track_id, forecast.rows - 1)] = forecast
        gap, count = forecast_gap(expected, found, video_id)
        worst, compared = max(worst, gap), compared + count
    assert compared == len(expected)
    assert worst < 1e-5, worst


@pytest.mark.slow
def test_visual_mode_needs_the_image_and_the_cache(visual_run, tmp_path):
    root, _, run_dir = visual_run
    predictor = OnlinePredictor.load(run_dir, WIDTH, HEIGHT)
    video = jaad.read_video(root, jaad.list_videos(root)[0])
    pedestrians, _ = frame_inputs(video, 0)
    with pytest.raises(InputError, match="needs the frame's image"):
        predictor.update(0, pedestrians)
    with pytest.raises(InputError, match=r"expected uint8 \(96, 160, 3\)"):
        predictor.update(1, pedestrians, image=np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(InputError, match="pass cache=PATH"):
        OnlinePredictor.load(run_dir, WIDTH, HEIGHT, cache=tmp_path / "moved.h5")
