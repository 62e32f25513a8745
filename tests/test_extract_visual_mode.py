"""`stipgraph features --mode visual` end to end on synthetic JAAD, STIP and PIE videos, then stage two; refusals."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Callable

import cv2
import h5py
import pyarrow.parquet as pq
import pytest
import torch
from click.testing import CliRunner, Result

from stipgraph.cache.lock import lock_path
from stipgraph.cache.reader import open_cache
from stipgraph.cache.schema import index_path
from stipgraph.cache.writer import parts_dir
from stipgraph.cli import main
from stipgraph.datasets import jaad, synth
from stipgraph.datasets.registry import get_reader
from stipgraph.extract import geometry
from stipgraph.extract.config import FeaturesConfig, config_json
from stipgraph.extract.encoders import IMAGENET_FILE
from stipgraph.extract.run import run_features
from stipgraph.graphmodel.evaluation import evaluate
from stipgraph.graphmodel.training import train
from stipgraph.graphmodel.settings.config import EvalConfig
from stipgraph.graphmodel.settings.options import train_config

torch.set_num_threads(1)
FRAMES, WIDTH, HEIGHT, SIZE, MAX_OBJECTS = 24, 160, 96, 64, 2
SYNTH = {"jaad": {"videos": 3, "seed": 0}, "stip": {"videos": 3, "seed": 2}, "pie": {"videos": 2, "seed": 2}}
"""Seeds whose tiny datasets hold behaviour tracks of >= 16 frames in both train and val."""
METRIC_KEYS = ("protocol", "split", "horizon", "samples", "accuracy_mean", "accuracy_last", "auc",
               "auc_benchmark", "f1", "precision", "recall", "ece", "onset")


def features(dataset: str, root: Path, out: Path, *extra: str, encoder: str | None = "random") -> Result:
    """`stipgraph features --mode visual` through the real command line; with an `encoder`, at a small input size."""
    args = ["features", "--dataset", dataset, "--root", root, "--out", out, "--mode", "visual",
            "--max-objects", MAX_OBJECTS, "--no-progress", *extra]
    if encoder is not None:
        args += ["--encoder", encoder, "--input-size", SIZE]
    return CliRunner().invoke(main, [str(a) for a in args])


def assert_one_line_failure(result: Result, *needles: str) -> str:
    """Exit code 2 and exactly one stderr line, holding every needle; no traceback."""
    assert result.exit_code == 2, (result.output, result.exception)
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, result.stderr
    assert "Traceback" not in result.output
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


def assert_nothing_complete(out: Path) -> None:
    """No cache, no index and no lock at `out` (finished parts may remain)."""
    assert not out.exists() and not index_path(out).exists() and not lock_path(out).exists()


def video_digests(path: Path) -> dict[str, str]:
    """Video id -> its `sha256` attribute, which covers every array and attribute of the video."""
    with h5py.File(path, "r") as handle:
        return {video: str(group.attrs["sha256"]) for video, group in handle["videos"].items()}


def count_jaad_reads(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """Record the videos `run_features` reads (finished parts are not read again)."""
    real, calls = jaad.read_video, []

    def read_video(root, video_id, **options):
        calls.append(video_id)
        return real(root, video_id, **options)

    monkeypatch.setattr(jaad, "read_video", read_video)
    return calls


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> Callable[[str], tuple[Path, Path]]:
    """`built(dataset)` -> (synthetic root, its visual cache), made once per module; treat as read-only."""
    done: dict[str, tuple[Path, Path]] = {}

    def build(dataset: str) -> tuple[Path, Path]:
        if dataset not in done:
            folder = tmp_path_factory.mktemp(f"visual_{dataset}")
            root = synth.generate(dataset, folder / "root", frames=FRAMES, width=WIDTH, height=HEIGHT, **SYNTH[dataset])
            out = folder / "cache.h5"
            result = features(dataset, root, out)
            assert result.exit_code == 0, (result.output, result.exception)
            done[dataset] = root, out
        return done[dataset]

    return build


@pytest.fixture
def jaad_copy(built, tmp_path: Path) -> Path:
    """A writable copy of the synthetic JAAD root of `built("jaad")`."""
    root, _ = built("jaad")
    return Path(shutil.copytree(root, tmp_path / "jaad"))


@pytest.mark.parametrize("dataset", ["jaad", "stip", "pie"])
@pytest.mark.slow
def test_visual_cache_then_train_and_eval(built, dataset, tmp_path):
    root, cache = built(dataset)
    reader = get_reader(dataset)
    with h5py.File(cache, "r") as handle:
        attrs = dict(handle.attrs)
    assert attrs["mode"] == "visual" and attrs["complete"]
    assert attrs["encoder"] == "visual-v1 appearance=resnet18/random/seed0 mask=resnet18/random/seed1 segmenter=gt-boxes"
    assert attrs["weights"] == "appearance=random init, seed 0; mask=random init, seed 1"
    preprocessing = json.loads(attrs["preprocessing"])
    assert preprocessing["appearance"]["input_size"] == preprocessing["mask"]["input_size"] == SIZE
    config = json.loads(attrs["config_json"])
    assert config["mode"] == "visual" and config["encoder"] == attrs["encoder"]
    assert config["visual"]["preprocessing"] == preprocessing and config["visual"]["batch_size"] == 32
    assert len(json.loads(attrs["pedestrian_fields"])) == len(json.loads(attrs["object_fields"])) == 512

    rows = pq.read_table(index_path(cache)).to_pylist()
    expected = [(v, t.track_id) for v in reader.list_videos(root) for t in reader.read_video(root, v).tracks]
    assert [(row["video"], row["track"]) for row in rows] == expected
    with open_cache(cache, verify="full") as opened:
        track = opened.load_track(rows[0]["video"], rows[0]["track"])
        assert track.pedestrian.shape[1] == 512 and track.pedestrian.any()

    run = tmp_path / "run"
    summary = train.run(train_config(cache=cache, out=run, obs_frames=8, horizon_frames=8, stride_frames=8, epochs=1,
                                    num_threads=1, progress=False))
    assert summary["best_epoch"] == 1
    metrics_file = tmp_path / "val.json"
    result = evaluate.run(EvalConfig(cache=cache, checkpoint=run, split="val", json_out=metrics_file, num_threads=1))
    assert result["samples"] > 0
    assert set(METRIC_KEYS) <= set(json.loads(metrics_file.read_text()))


def test_stip_three_cameras_join_side_tracks_and_front_only_leaves_them_out(built, tmp_path):
    root, cache = built("stip")
    rows = pq.read_table(index_path(cache)).to_pylist()
    side = [row["track"] for row in rows if row["track"].startswith(("left:", "right:"))]
    assert side, "the synthetic STIP set has side-camera tracks"
    with h5py.File(cache, "r") as handle:
        assert json.loads(handle.attrs["config_json"])["visual"]["cameras"] == {
            "idx00": "front", "idx98": "left", "idx99": "right"}

    video = rows[0]["video"]
    out = run_features(FeaturesConfig(dataset="stip", root=root, out=tmp_path / "front.h5", mode="visual",
                                      encoder="random", input_size=SIZE, max_objects=MAX_OBJECTS, videos=[video],
                                      segmenter="stip", three_camera=False, progress=False))
    front_rows = pq.read_table(index_path(out)).to_pylist()
    assert [row["track"] for row in front_rows] == [row["track"] for row in rows
                                                   if row["video"] == video and ":" not in row["track"]]
    with h5py.File(out, "r") as handle:
        assert "segmenter=stip-instances-mapillary" in handle.attrs["encoder"]
        assert json.loads(handle.attrs["config_json"])["visual"]["cameras"] == {"idx00": "front"}


@pytest.mark.slow
def test_missing_imagenet_weights_exit_2_before_anything_is_written(jaad_copy, tmp_path):
    torch_home = tmp_path / "empty_torch_home"
    out = tmp_path / "c.h5"
    command = [sys.executable, "-m", "stipgraph.cli", "features", "--dataset", "jaad", "--root", str(jaad_copy),
               "--out", str(out), "--mode", "visual", "--no-progress"]  # the default encoder: imagenet
    done = subprocess.run(command, capture_output=True, text=True, timeout=120,
                          env={**os.environ, "TORCH_HOME": str(torch_home)})
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and IMAGENET_FILE in lines[0] and str(torch_home / "hub") in lines[0], done.stderr
    given = tmp_path / "nowhere" / "resnet18.pth"
    assert_one_line_failure(features("jaad", jaad_copy, out, "--weights", given, encoder="imagenet"), str(given))
    assert_nothing_complete(out)
    assert not parts_dir(out).exists()


@pytest.mark.slow
def test_unreadable_video_keeps_finished_videos_and_resumes(built, jaad_copy, tmp_path, monkeypatch):
    _, clean = built("jaad")
    videos = jaad.list_videos(jaad_copy)
    broken = jaad_copy / "JAAD_clips" / f"{videos[1]}.mp4"
    original = broken.read_bytes()
    broken.write_bytes(b"\x00garbage, not an mp4\xff" * 100)
    out = tmp_path / "c.h5"
    assert_one_line_failure(features("jaad", jaad_copy, out), str(broken), "cannot open as a video")
    assert_nothing_complete(out)
    assert sorted(p.name for p in parts_dir(out).glob("*.h5")) == [f"{videos[0]}.h5"]

    broken.write_bytes(original)
    calls = count_jaad_reads(monkeypatch)
    assert features("jaad", jaad_copy, out).exit_code == 0
    assert calls == videos[1:], "the finished video is not extracted again"
    assert not parts_dir(out).exists()
    assert video_digests(out) == video_digests(clean)


@pytest.mark.slow
def test_shorter_video_keeps_finished_videos_refuses_other_options_and_resumes(built, jaad_copy, tmp_path, monkeypatch):
    _, clean = built("jaad")
    videos = jaad.list_videos(jaad_copy)
    short = jaad_copy / "JAAD_clips" / f"{videos[-1]}.mp4"
    original = short.read_bytes()
    capture = cv2.VideoCapture(str(short))
    frames = [capture.read()[1] for _ in range(5)]
    capture.release()
    writer = cv2.VideoWriter(str(short), cv2.VideoWriter_fourcc(*"mp4v"), 30, (WIDTH, HEIGHT))
    for frame in frames:
        writer.write(frame)
    writer.release()
    out = tmp_path / "c.h5"
    assert_one_line_failure(features("jaad", jaad_copy, out), str(short), "video ends after frame 4")
    assert_nothing_complete(out)
    assert sorted(p.name for p in parts_dir(out).glob("*.h5")) == [f"{v}.h5" for v in videos[:-1]]

    short.write_bytes(original)
    other = features("jaad", jaad_copy, out, "--batch-size", "8")
    assert_one_line_failure(other, str(parts_dir(out)), "another configuration")
    calls = count_jaad_reads(monkeypatch)
    assert features("jaad", jaad_copy, out).exit_code == 0
    assert calls == videos[-1:]
    assert video_digests(out) == video_digests(clean)


@pytest.mark.parametrize(
    "args, needles",
    [
        (["--mode", "geometry", "--encoder", "random"], ["encoder", "mode 'visual' only"]),
        (["--mode", "geometry", "--input-size", "64"], ["input_size", "mode 'visual' only"]),
        (["--mode", "visual", "--front-only"], ["three_camera", "stip dataset only"]),
        (["--mode", "visual", "--segmenter", "stip"], ["segmenter 'stip'"]),
        (["--mode", "visual", "--encoder", "random", "--weights", "w.pth"], ["w.pth", "'imagenet' only"]),
        (["--mode", "visual", "--segmenter-weights", "m.pth"], ["m.pth", "'maskrcnn' only"]),
        (["--mode", "visual", "--encoder", "no-such-checkpoint.pt"], ["no-such-checkpoint.pt"]),
    ],
)
def test_misplaced_visual_options_are_one_line_errors(jaad_copy, tmp_path, args, needles):
    out = tmp_path / "c.h5"
    result = CliRunner().invoke(main, ["features", "--dataset", "jaad", "--root", str(jaad_copy), "--out", str(out),
                                       "--no-progress", *args])
    assert_one_line_failure(result, *needles)
    assert_nothing_complete(out)
    assert not parts_dir(out).exists()


def test_geometry_config_json_has_no_visual_keys(jaad_copy, tmp_path):
    cfg = FeaturesConfig(dataset="jaad", root=jaad_copy, out=tmp_path / "c.h5")
    content = json.loads(config_json(cfg, geometry.feature_mode(cfg)))
    assert sorted(content) == ["dataset", "encoder", "max_objects", "mode", "root", "schema_version", "split_type",
                               "videos"]
