"""`stipgraph predict`: a synthetic JAAD video and a geometry run in, an mp4 out with the source's frame count
and size and the forecast boxes drawn where the annotations put them; one's own clip through --annotations;
a blank canvas where the dataset has no video; one-line refusals."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from click.testing import CliRunner
from support.online_runs import train_run

from stipgraph.cli import main
from stipgraph.datasets import jaad, synth
from stipgraph.extract.video import iter_frames, probe_video
from stipgraph.render import BLANK_GREY, draw_forecast, probability_colour

FRAMES, WIDTH, HEIGHT = 40, 320, 180


@pytest.fixture(scope="module")
def scene(tiny_cache, tmp_path_factory):
    """(synthetic JAAD root, one video id with pedestrians, a geometry run trained on real JAAD annotations)."""
    folder = tmp_path_factory.mktemp("render")
    root = synth.generate("jaad", folder / "root", videos=1, seed=0, frames=FRAMES, width=WIDTH, height=HEIGHT)
    return root, jaad.list_videos(root)[0], train_run(tiny_cache, folder / "run")


def invoke(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def outline_difference(source, rendered, box):
    """Mean absolute RGB difference on a box's outline (pixels inside the image)."""
    x1, y1, x2, y2 = (int(round(v)) for v in np.clip(box, 0, [WIDTH - 1, HEIGHT - 1] * 2))
    edge = np.zeros(source.shape[:2], bool)
    edge[y1 : y2 + 1, [x1, x2]] = True
    edge[[y1, y2], x1 : x2 + 1] = True
    return float(np.abs(source.astype(int) - rendered.astype(int))[edge].mean())


def test_predict_draws_forecasts_over_the_video(scene, tmp_path):
    root, video_id, run_dir = scene
    out = tmp_path / "forecast.mp4"
    result = invoke("predict", "--dataset", "jaad", "--root", root, "--video", video_id, "--checkpoint", run_dir,
                    "--out", out, "--no-progress")
    assert result.exit_code == 0, (result.output, result.exception)
    source_path = jaad.video_path(root, video_id)
    info, source_info = probe_video(out), probe_video(source_path)
    assert (info.n_frames, info.width, info.height) == (source_info.n_frames, WIDTH, HEIGHT) == (FRAMES, WIDTH, HEIGHT)
    video = jaad.read_video(root, video_id)
    rendered = dict(iter_frames(out, range(FRAMES)))
    source = dict(iter_frames(source_path, range(FRAMES)))
    checked = 0
    for track in video.tracks:
        for frame, box in zip(track.frames.tolist(), track.boxes):
            if box[2] - box[0] >= 4 and box[3] - box[1] >= 4:
                assert outline_difference(source[frame], rendered[frame], box) > 20, (track.track_id, frame)
                checked += 1
    assert checked > 20
    untouched = np.ones((HEIGHT, WIDTH), bool)  # far from every box and bar of the video
    for track in video.tracks:
        for box in track.boxes:
            x1, y1, x2, y2 = (int(v) for v in box)
            untouched[max(y1 - 24, 0) : y2 + 24, max(x1 - 24, 0) : max(x2, x1 + 60) + 24] = False
    difference = np.mean([np.abs(source[f].astype(int) - rendered[f].astype(int))[untouched].mean() for f in source])
    assert difference < 8


def test_own_clip_and_blank_canvas(scene, tmp_path):
    root, video_id, run_dir = scene
    clip = tmp_path / "clip.mp4"
    shutil.copyfile(jaad.video_path(root, video_id), clip)
    annotations = jaad.annotation_path(root, "annotations", video_id)
    out = tmp_path / "own.mp4"
    result = invoke("predict", "--annotations", annotations, "--clip", clip, "--checkpoint", run_dir, "--out", out,
                    "--no-progress")
    assert result.exit_code == 0, (result.output, result.exception)
    assert (probe_video(out).n_frames, probe_video(out).width) == (FRAMES, WIDTH)
    blank = tmp_path / "blank.mp4"
    result = invoke("predict", "--annotations", annotations, "--checkpoint", run_dir, "--out", blank, "--no-progress")
    assert result.exit_code == 0 and "blank canvas" in result.output, (result.output, result.exception)
    info = probe_video(blank)
    assert (info.n_frames, info.width, info.height) == (FRAMES, WIDTH, HEIGHT)
    frame = next(iter_frames(blank, [FRAMES - 1]))[1]
    assert abs(float(np.median(frame)) - BLANK_GREY) <= 6  # mp4v shifts flat colours a little


def test_refusals_are_one_line(scene, tmp_path):
    root, video_id, run_dir = scene
    other = synth.generate("jaad", tmp_path / "short", videos=1, seed=1, frames=12, width=WIDTH, height=HEIGHT)
    short = jaad.video_path(other, jaad.list_videos(other)[0])  # a clip of another video, shorter than these boxes
    cases = [
        (("predict", "--dataset", "jaad", "--root", root, "--video", "video_9999", "--checkpoint", run_dir,
          "--out", tmp_path / "x.mp4"), "video_9999"),
        (("predict", "--dataset", "jaad", "--root", root, "--checkpoint", run_dir, "--out", tmp_path / "x.mp4"),
         "--video"),
        (("predict", "--dataset", "jaad", "--root", root, "--video", video_id, "--checkpoint", run_dir,
          "--out", tmp_path / "x.avi"), ".mp4"),
        (("predict", "--annotations", tmp_path / "none.xml", "--checkpoint", run_dir, "--out", tmp_path / "x.mp4"),
         "none.xml"),
        (("predict", "--annotations", jaad.annotation_path(root, "annotations", video_id), "--clip", short,
          "--checkpoint", run_dir, "--out", tmp_path / "x.mp4"), "the clip has 12 frames"),
    ]
    for args, needle in cases:
        result = invoke(*args)
        assert result.exit_code == 2, (args, result.output)
        lines = [line for line in result.stderr.splitlines() if line.strip()]
        assert len(lines) == 1 and needle in lines[0], result.stderr
    assert not (tmp_path / "x.mp4").exists()


def test_draw_forecast_colours_by_probability():
    from stipgraph.online import Prediction

    image = np.zeros((60, 80, 3), np.uint8)
    draw_forecast(image, np.array([20.0, 25.0, 40.0, 55.0]), Prediction("a", np.array([0.1, 0.9]), np.zeros(2), True, 30))
    assert tuple(image[40, 20]) == probability_colour(0.9) == (255, 51, 0)
    assert probability_colour(0.0) == (0, 255, 0) and image[5:25].any()  # the bar above the box
