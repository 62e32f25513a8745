"""Online test helpers: tiny crossing runs, eval's probabilities per window, annotated boxes fed frame by frame."""

from __future__ import annotations

import numpy as np

from stipgraph.cache.reader import open_cache
from stipgraph.graphmodel.training import rundir, train
from stipgraph.graphmodel.scoring.calibrate import apply_temperature
from stipgraph.graphmodel.settings.options import train_config
from stipgraph.online import Pedestrian

OBS, HORIZON = 10, 6


def train_run(cache, out, obs_frames=OBS, horizon_frames=HORIZON, **settings):
    """A one-epoch run of hidden size 16 on `cache` (settings: more training or model options)."""
    train.run(train_config(cache=cache, out=out, obs_frames=obs_frames, horizon_frames=horizon_frames, epochs=1,
                           batch_size=32, hidden_size=16, edge_dim=8, num_threads=1, progress=False, **settings))
    return out


def eval_probabilities(run_dir, cache_path, split="val", hidden=False):
    """(video, track, last observed row) -> the probabilities `eval` scores for that window (`hidden`: with every
    appearance flag hidden, as `eval --hide-appearance` scores them)."""
    loaded = rundir.load_run(run_dir)
    with open_cache(cache_path) as cache:
        samples = loaded.spec.task.sample_set(cache, split, loaded.train)
        logits = loaded.predict(samples.hidden_appearance() if hidden else samples, loaded.horizon)["future_logits"]
    return {(w.video, w.track, w.stop - 1): apply_temperature(row, 1.0) for w, row in zip(samples.windows, logits)}


def forecast_gap(expected, found, video_id):
    """(largest |online - eval| probability, windows compared) over the windows of `video_id` in `expected`
    (`eval_probabilities`), each of which must have a complete forecast in `found` ((track, row) -> Prediction)."""
    worst, compared = 0.0, 0
    for (video, track, row), probabilities in expected.items():
        if video == video_id:
            assert found[(track, row)].complete
            worst = max(worst, float(np.abs(found[(track, row)].probabilities - probabilities).max()))
            compared += 1
    return worst, compared


def frame_inputs(video, frame):
    """Every person box of one frame in reader order, as a tracker would report them."""
    pedestrians = []
    for track in video.tracks:
        hits = np.flatnonzero(track.frames == frame)
        if len(hits):
            row = int(hits[0])
            pedestrians.append(Pedestrian(track.track_id, track.boxes[row].tolist(), int(track.occlusion[row])))
    context = {name: values[frame] for name, values in video.context.items()}
    return pedestrians, context


def stream_video(predictor, video):
    """(track, row) -> Prediction over every frame of a video."""
    predictor.reset(video.scene)
    found = {}
    for frame in range(video.n_frames):
        pedestrians, context = frame_inputs(video, frame)
        for track_id, forecast in predictor.update(frame, pedestrians, context=context).items():
            found[(track_id, forecast.rows - 1)] = forecast
    return found
