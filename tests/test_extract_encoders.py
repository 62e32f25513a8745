"""Frozen ResNet-18 encoders: determinism, shapes, frozen state, and weights found or refused offline."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stipgraph.errors import InputError
from stipgraph.extract.encoders import (
    FEATURE_DIM,
    IMAGENET_FILE,
    file_sha256,
    imagenet_preprocessing,
    load_encoder,
    resnet18_trunk,
)

torch.set_num_threads(1)
SIZE = 32  # the smallest input ResNet-18 reduces to one 1x1 cell; keeps the tests fast


def images(batch: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (batch, SIZE, SIZE, 3), dtype=np.uint8)


def test_random_encoder_is_deterministic_and_512_wide():
    first = load_encoder("random", seed=3, input_size=SIZE)
    second = load_encoder("random", seed=3, input_size=SIZE)
    other = load_encoder("random", seed=4, input_size=SIZE)
    batch = images(3)
    a, b, c = first.encode(batch), second.encode(batch), other.encode(batch)
    assert a.shape == (3, FEATURE_DIM) and a.dtype == np.float32
    assert np.all(np.isfinite(a))
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    assert first.identity == "resnet18/random/seed3"


def test_random_init_leaves_global_rng_alone():
    torch.manual_seed(11)
    expected = torch.rand(1)
    torch.manual_seed(11)
    load_encoder("random", seed=0, input_size=SIZE)
    assert torch.rand(1) == expected


def test_encoder_is_frozen():
    encoder = load_encoder("random", input_size=SIZE)
    assert not encoder.module.training
    assert all(not p.requires_grad for p in encoder.module.parameters())
    features = encoder.encode(torch.rand(2, SIZE, SIZE, 3))
    assert isinstance(features, np.ndarray) and features.shape == (2, FEATURE_DIM)


def test_batches_are_independent_and_float_matches_uint8():
    encoder = load_encoder("random", input_size=SIZE)
    batch = images(4, seed=1)
    together = encoder.encode(batch)
    alone = np.concatenate([encoder.encode(batch[i : i + 1]) for i in range(4)])
    np.testing.assert_allclose(together, alone, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(encoder.encode(batch.astype(np.float32) / 255), together, rtol=1e-4, atol=1e-5)
    assert encoder.encode(np.zeros((0, SIZE, SIZE, 3), np.uint8)).shape == (0, FEATURE_DIM)


def test_other_sizes_are_resized():
    encoder = load_encoder("random", input_size=SIZE)
    assert encoder.encode(images(1).repeat(2, axis=1)).shape == (1, FEATURE_DIM)


def test_preprocessing_comes_from_the_weights():
    prep = imagenet_preprocessing()
    assert prep["input_size"] == 224 and prep["weights_resize_size"] == 256
    assert prep["mean"] == pytest.approx([0.485, 0.456, 0.406])
    assert prep["std"] == pytest.approx([0.229, 0.224, 0.225])
    assert imagenet_preprocessing(112)["input_size"] == 112


def test_missing_imagenet_weights_name_the_file(hub_dir):
    with pytest.raises(InputError) as error:
        load_encoder("imagenet")
    message = str(error.value)
    assert str(hub_dir / "checkpoints" / IMAGENET_FILE) in message
    assert "--weights" in message and "nothing is downloaded" in message


def test_imagenet_weights_from_a_given_file(tmp_path, hub_dir):
    with torch.random.fork_rng():
        torch.manual_seed(5)
        reference = resnet18_trunk()
    weights = tmp_path / "my-resnet18.pth"
    state = reference.state_dict()
    state["fc.weight"], state["fc.bias"] = torch.zeros(1000, 512), torch.zeros(1000)  # as torchvision saves it
    torch.save(state, weights)
    encoder = load_encoder("imagenet", weights_file=weights, input_size=SIZE)
    sha = file_sha256(weights)
    assert encoder.identity == f"resnet18/imagenet1k_v1/{sha[:8]}"
    assert sha in encoder.weights
    expected = load_encoder("random", seed=5, input_size=SIZE)
    np.testing.assert_allclose(encoder.encode(images(2)), expected.encode(images(2)), rtol=1e-5, atol=1e-6)


def test_imagenet_weights_found_in_hub_cache(hub_dir):
    (hub_dir / "checkpoints").mkdir(parents=True)
    torch.save(resnet18_trunk().state_dict(), hub_dir / "checkpoints" / IMAGENET_FILE)
    assert load_encoder("imagenet", input_size=SIZE).identity.startswith("resnet18/imagenet1k_v1/")


def test_wrong_weights_file_is_an_input_error(tmp_path):
    bad = tmp_path / "bad.pth"
    torch.save({"conv1.weight": torch.zeros(1)}, bad)
    with pytest.raises(InputError, match="not a ResNet-18 state_dict"):
        load_encoder("imagenet", weights_file=bad)
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"not torch")
    with pytest.raises(InputError, match="cannot read"):
        load_encoder("imagenet", weights_file=garbage)


@pytest.mark.slow
def test_pretrain_checkpoint_roles(tmp_path):
    with torch.random.fork_rng():
        torch.manual_seed(1)
        appearance = resnet18_trunk().state_dict()
        torch.manual_seed(2)
        mask = resnet18_trunk().state_dict()
    checkpoint = tmp_path / "pretrain.pt"
    torch.save({"appearance": appearance, "mask": mask, "config": {"epochs": 1}}, checkpoint)
    batch = images(2)
    got_a = load_encoder(checkpoint, role="appearance", input_size=SIZE)
    got_m = load_encoder(str(checkpoint), role="mask", input_size=SIZE)
    assert got_a.identity.startswith("resnet18/pretrain-appearance/")
    assert got_m.identity.startswith("resnet18/pretrain-mask/")
    np.testing.assert_allclose(got_a.encode(batch), load_encoder("random", seed=1, input_size=SIZE).encode(batch), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(got_m.encode(batch), load_encoder("random", seed=2, input_size=SIZE).encode(batch), rtol=1e-5, atol=1e-6)


def test_bad_checkpoint_and_kind(tmp_path):
    checkpoint = tmp_path / "other.pt"
    torch.save({"model": {}}, checkpoint)
    with pytest.raises(InputError, match="no 'mask' state_dict"):
        load_encoder(checkpoint, role="mask")
    with pytest.raises(InputError, match="'imagenet', 'random' or a checkpoint"):
        load_encoder(tmp_path / "nothing.pt")
    with pytest.raises(InputError, match="role"):
        load_encoder("random", role="context")
