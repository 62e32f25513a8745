"""Concat pretraining on a tiny synthetic JAAD root: checkpoint layout, loading as encoders, changed weights, streaming."""

from __future__ import annotations

import csv
import json
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from stipgraph.datasets.registry import get_reader
from stipgraph.datasets.synth import generate
from stipgraph.errors import InputError
from stipgraph.extract.encoders import load_encoder
from stipgraph.extract.masks import context_mask_image, pedestrian_crop
from stipgraph.extract.pretrain import (
    CHECKPOINT_FILE,
    CONFIG_FILE,
    METRICS_FILE,
    PretrainConfig,
    VideoPlan,
    plan_windows,
    run_pretrain,
    window_images,
)
from stipgraph.extract.segmenters import GroundTruthSegmenter
from stipgraph.extract.video import iter_frames

torch.set_num_threads(1)
SIZE = 32  # smallest input ResNet-18 takes; keeps a training step cheap


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory) -> Path:
    """Synthetic JAAD: two train videos (one with behaviour tracks) and one val video, 32 frames of 96x64."""
    return generate("jaad", tmp_path_factory.mktemp("pretrain") / "jaad", videos=3, frames=32, width=96, height=64)


def config(root: Path, out: Path, **changes) -> PretrainConfig:
    options = dict(dataset="jaad", root=root, out=out, init="random", obs_frames=4, horizon_frames=4,
                   stride_frames=8, batch_size=4, input_size=SIZE, lr=1e-3, max_windows=6, num_threads=1,
                   progress=False)
    options.update(changes)
    return PretrainConfig(**options)


@pytest.fixture(scope="module")
def run(synth_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    started = time.perf_counter()
    path = run_pretrain(config(synth_root, out))
    return path, out, time.perf_counter() - started


@pytest.mark.slow
def test_one_epoch_writes_checkpoint_config_and_metrics(run):
    path, out, seconds = run
    assert path == out / CHECKPOINT_FILE and path.is_file()
    assert seconds < 30
    checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    assert set(checkpoint) == {"appearance", "mask", "config"}
    assert checkpoint["config"]["preprocessing"]["input_size"] == SIZE
    assert checkpoint["config"]["model"] == "concat"
    stored = json.loads((out / CONFIG_FILE).read_text())
    assert stored["train_windows"] == 6 and stored["val_windows"] == 6
    assert stored["val_videos"] == ["video_0003"]
    rows = list(csv.DictReader(open(out / METRICS_FILE)))
    assert len(rows) == 1 and rows[0]["epoch"] == "1"
    assert rows[0]["train_windows"] == "6" and rows[0]["val_windows"] == "6"
    assert 0.0 <= float(rows[0]["val_accuracy_mean"]) <= 1.0
    assert np.isfinite(float(rows[0]["train_loss"])) and np.isfinite(float(rows[0]["val_loss"]))
    assert not list(out.glob("*.tmp"))


@pytest.mark.slow
def test_checkpoint_loads_as_both_encoders_with_trained_weights(run):
    path, _, _ = run
    images = np.random.default_rng(0).integers(0, 256, (3, SIZE, SIZE, 3), dtype=np.uint8)
    for role in ("appearance", "mask"):
        trained = load_encoder(path, role=role)
        initial = load_encoder("random", role=role, seed=0, input_size=SIZE)
        assert trained.input_size == SIZE  # from the checkpoint's preprocessing
        assert trained.identity.startswith(f"resnet18/pretrain-{role}/")
        assert not any(p.requires_grad for p in trained.module.parameters())  # frozen again once loaded
        changed = [
            name for name, value in trained.module.state_dict().items()
            if value.is_floating_point() and not torch.equal(value, initial.module.state_dict()[name])
        ]
        assert "conv1.weight" in changed and "layer4.1.conv2.weight" in changed  # gradients reached both ends
        features = trained.encode(images)
        assert features.shape == (3, 512)
        assert not np.allclose(features, initial.encode(images), atol=1e-4)


def test_window_images_match_a_direct_crop_and_are_streamed(synth_root):
    video = get_reader("jaad").read_video(synth_root, "video_0002")
    windows = plan_windows(video, obs_frames=4, horizon_frames=4, stride_frames=8, frame_step=2)
    assert windows and all(np.all(np.diff(w.rows) == 2) for w in windows)
    plan = VideoPlan(video, get_reader("jaad").video_path(synth_root, "video_0002"), windows)
    items = list(window_images(plan, GroundTruthSegmenter(), SIZE))
    assert sorted(id(w) for w, _, _ in items) == sorted(id(w) for w in windows)
    ends = [int(w.frames[-1]) for w, _, _ in items]
    assert ends == sorted(ends)  # each window comes out as soon as its last frame is decoded
    window, crops, contexts = items[0]
    assert crops.shape == contexts.shape == (4, SIZE, SIZE, 3) and crops.dtype == np.uint8
    frame, rgb = next(iter_frames(plan.path, [int(window.frames[1])]))
    box = video.tracks[window.track_index].boxes[window.rows[1]]
    np.testing.assert_array_equal(crops[1], pedestrian_crop(rgb, box, SIZE))
    objects = GroundTruthSegmenter().segment(video, frame)
    canvas = np.array([0, 0, video.width, video.height], np.float32)
    np.testing.assert_array_equal(contexts[1], context_mask_image([(o.mask, o.origin) for o in objects], canvas, SIZE))


def test_bad_options_and_missing_inputs_are_input_errors(synth_root, tmp_path):
    with pytest.raises(InputError, match="no train windows"):
        run_pretrain(config(synth_root, tmp_path / "a", obs_frames=30, horizon_frames=30))
    with pytest.raises(InputError, match="must be >= 1"):
        run_pretrain(config(synth_root, tmp_path / "b", batch_size=0))
    with pytest.raises(InputError, match="unknown encoder init"):
        run_pretrain(config(synth_root, tmp_path / "c", init="resnet"))
    with pytest.raises(InputError, match="ImageNet ResNet-18 weights not found"):
        run_pretrain(config(synth_root, tmp_path / "d", init="imagenet", weights=tmp_path / "none.pth"))
    broken = generate("jaad", tmp_path / "novideo", videos=2, frames=32, width=96, height=64, write_videos=False)
    with pytest.raises(InputError, match="video file not found"):
        run_pretrain(config(broken, tmp_path / "e"))


@pytest.mark.slow
def test_a_checkpoint_write_that_fails_keeps_the_earlier_checkpoint_and_no_temporary_file(run, synth_root,
                                                                                          tmp_path, monkeypatch):
    """The checkpoint goes through stipgraph.io: a disk that fills up half-way through torch.save leaves
    the earlier checkpoint as it was, no temporary file, and one line naming the checkpoint."""
    path, _, _ = run
    out = tmp_path / "run"
    out.mkdir()
    earlier = out / CHECKPOINT_FILE
    earlier.write_bytes(path.read_bytes())

    def disk_full(obj, handle) -> None:
        handle.write(b"half a checkpoint")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(torch, "save", disk_full)
    with pytest.raises(InputError, match="cannot write the checkpoint") as error:
        run_pretrain(config(synth_root, out, max_windows=2))
    assert str(error.value).startswith(f"{earlier}: ") and "\n" not in str(error.value)
    assert earlier.read_bytes() == path.read_bytes()
    assert sorted(p.name for p in out.iterdir()) == sorted([CHECKPOINT_FILE, CONFIG_FILE, METRICS_FILE])
