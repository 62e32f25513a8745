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
from stipgraph.render import BLANK_GREY, Style, draw_forecast, draw_frame_panels, draw_legend, probability_colour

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
    style = Style.for_frame(WIDTH, HEIGHT)
    chart_width, chart_height = style.chart
    untouched = np.ones((HEIGHT, WIDTH), bool)  # far from every box, label and chart, outside the panels
    for track in video.tracks:
        for box in track.boxes:
            x1, y1, x2, y2 = (int(v) for v in box)
            untouched[max(y1 - chart_height - 24, 0) : y2 + chart_height + 24,
                      max(x1 - chart_width - 24, 0) : x2 + chart_width + 24] = False
    panels = draw_frame_panels(np.zeros((HEIGHT, WIDTH, 3), np.uint8), FRAMES - 1, FRAMES, 30.0, "x" * 60, False,
                               style)
    for x1, y1, x2, y2 in (*panels.values(), draw_legend(np.zeros((HEIGHT, WIDTH, 3), np.uint8), 6, 10, True, style)):
        untouched[max(y1 - 4, 0) : y2 + 5, max(x1 - 4, 0) : x2 + 5] = False
    assert untouched.mean() > 0.05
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


def mot_lines(video, dropped, switch_at):
    """The video's person tracks as a tracker's MOTChallenge output (ids 1.., frames from 1), with the
    detection `dropped` = (track number, frame) left out and track 1 given id 99 from frame `switch_at` on."""
    lines, boxes = [], {}
    for number, track in enumerate(video.tracks, start=1):
        for frame, box in zip(track.frames.tolist(), track.boxes.tolist()):
            if (number, frame) == dropped:
                continue
            track_id = 99 if number == 1 and frame >= switch_at else number
            x1, y1, x2, y2 = box
            lines.append(f"{frame + 1},{track_id},{x1:.2f},{y1:.2f},{x2 - x1:.2f},{y2 - y1:.2f},0.9,-1,-1,-1")
            boxes.setdefault(frame, {})[str(track_id)] = [round(v, 2) for v in (x1, y1, x2 - x1, y2 - y1)]
    return "\n".join(sorted(lines, key=lambda line: int(line.split(",")[0]))) + "\n", boxes


def test_predict_own_video_with_a_trackers_output(scene, tmp_path):
    from stipgraph.online import OnlinePredictor, Pedestrian

    root, video_id, run_dir = scene
    clip = tmp_path / "street.mp4"
    shutil.copyfile(jaad.video_path(root, video_id), clip)
    video = jaad.read_video(root, video_id)
    first = video.tracks[0]
    dropped, switch_at = (1, int(first.frames[3])), int(first.frames[len(first.frames) // 2])
    text, boxes = mot_lines(video, dropped, switch_at)
    tracks = tmp_path / "street.txt"
    tracks.write_text(text)
    out, table = tmp_path / "street_forecast.mp4", tmp_path / "street.csv"
    result = invoke("predict", "--clip", clip, "--tracks", tracks, "--checkpoint", run_dir, "--out", out,
                    "--csv", table, "--no-progress")
    assert result.exit_code == 0, (result.output, result.exception)
    lines = result.output.splitlines()
    assert lines[0].startswith("inputs the tracks do not have, unknown to the model: other objects")
    assert "frame context" in lines[0] and "scene" in lines[0]
    assert (probe_video(out).n_frames, probe_video(out).width, probe_video(out).height) == (FRAMES, WIDTH, HEIGHT)
    rows = [line.split(",") for line in table.read_text().splitlines()]
    assert rows[0][:7] == ["frame", "track", "x1", "y1", "x2", "y2", "complete"] and len(rows[0]) == 7 + 6
    found = {(int(row[0]), row[1]): np.array(row[7:], float) for row in rows[1:]}
    assert {key for key in found} == {(frame, track) for frame, by_id in boxes.items() for track in by_id}
    assert (dropped[1], "1") not in found and (switch_at, "99") in found and (switch_at, "1") not in found
    predictor = OnlinePredictor.load(run_dir, WIDTH, HEIGHT, probe_video(clip).fps)  # no context, no scene
    for frame in range(FRAMES):
        pedestrians = [Pedestrian(track, [x, y, x + w, y + h])
                       for track, (x, y, w, h) in sorted(boxes.get(frame, {}).items(), key=lambda kv: int(kv[0]))]
        for track, forecast in predictor.update(frame, pedestrians).items():
            np.testing.assert_allclose(found[(frame, track)], forecast.probabilities, atol=2e-6)


def test_predict_tracks_refusals_are_one_line(scene, tmp_path):
    root, video_id, run_dir = scene
    clip = jaad.video_path(root, video_id)
    (tmp_path / "bad.txt").write_text("1,1,10,20,30,40,1\n2,1,abc,20,30,40,1\n")
    (tmp_path / "late.txt").write_text(f"{FRAMES + 5},1,10,20,30,40,1\n")
    cases = [
        (("--tracks", tmp_path / "bad.txt", "--clip", clip), "bad.txt: line 2: x is 'abc', not a number"),
        (("--tracks", tmp_path / "bad.txt"), "--tracks needs --clip"),
        (("--tracks", tmp_path / "late.txt", "--clip", clip), f"frame {FRAMES + 5} is outside the clip's frames"),
        (("--tracks", tmp_path / "bad.txt", "--clip", clip, "--annotations", tmp_path / "x.xml"), "not both"),
        (("--tracks", tmp_path / "late.txt", "--clip", tmp_path / "none.mp4"), "none.mp4: video file not found"),
        (("--clip", clip, "--track-classes", "mot", "--annotations", tmp_path / "x.xml"), "--track-classes goes"),
    ]
    for extra, needle in cases:
        args = ("predict", "--checkpoint", run_dir, "--out", tmp_path / "x.mp4", *extra)
        result = invoke(*args)
        assert result.exit_code == 2, (args, result.output)
        lines = [line for line in result.stderr.splitlines() if line.strip()]
        assert len(lines) == 1 and needle in lines[0], result.stderr
    assert not (tmp_path / "x.mp4").exists()


def test_overlay_text_regions_are_drawn():
    from stipgraph.extract.geometry import context_spec
    from stipgraph.online import Prediction
    from stipgraph.render import context_words

    width, height = 1920, 1080
    image = np.full((height, width, 3), BLANK_GREY, np.uint8)
    style = Style.for_frame(width, height)
    forecast = Prediction("ped_7", np.linspace(0.1, 0.9, 30), np.zeros(30), True, 30)
    truth = np.r_[np.zeros(12), np.ones(18)]
    regions = draw_forecast(image, np.array([800.0, 400, 860, 560]), forecast, "ped_7", truth, style)
    context = context_words({"traffic_light": 1, "vehicle_action": 1, "stop_sign": 1, "traffic_known": 1,
                             "vehicle_known": 1}, context_spec("jaad"))
    assert context == "traffic light red, ego moving_slow, stop sign"
    regions.update(draw_frame_panels(image, 12, 300, 30.0, context, True, style))
    regions["legend"] = draw_legend(image, 30, 30, True, style)
    assert set(regions) == {"label", "chart", "frame", "banner", "context", "legend"}
    for name, (x1, y1, x2, y2) in regions.items():
        patch = image[y1:y2 + 1, x1:x2 + 1].astype(int)
        assert x2 - x1 >= 20 and y2 - y1 >= 10, name
        assert (patch != BLANK_GREY).any(axis=2).mean() > 0.9, name  # a filled panel, not the canvas
        if name != "chart":
            assert (patch.min(axis=2) > 200).sum() > 30 or name in ("label", "banner"), name  # white text
    label = image[regions["label"][1]:regions["label"][3] + 1, regions["label"][0]:regions["label"][2] + 1]
    assert (np.abs(label.astype(int) - probability_colour(0.9)).sum(axis=2) < 60).sum() > 30  # text in its colour
    chart = image[regions["chart"][1]:regions["chart"][3] + 1, regions["chart"][0]:regions["chart"][2] + 1]
    assert (np.abs(chart.astype(int) - (80, 200, 255)).sum(axis=2) < 30).sum() > 20  # the ground truth line
    assert (np.abs(chart.astype(int) - probability_colour(0.1)).sum(axis=2) < 90).sum() > 5  # the forecast's start
    assert (np.abs(chart.astype(int) - probability_colour(0.9)).sum(axis=2) < 90).sum() > 5  # and its end
    without = np.full((height, width, 3), BLANK_GREY, np.uint8)
    assert "banner" not in draw_frame_panels(without, 12, 300, 30.0, "", False, style)
