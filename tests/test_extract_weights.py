"""Pretrained weights: fetched through torchvision's weights API from a local file:// URL (its hash
check included), never fetched offline, and every failure one InputError naming the file to provide."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
import torch
from torchvision.models import Weights, WeightsEnum

from stipgraph.errors import InputError
from stipgraph.extract import encoders
from stipgraph.extract.encoders import load_encoder, resnet18_trunk
from stipgraph.extract.weights import OFFLINE_ENV, hub_path, offline_mode, weights_file


@pytest.fixture()
def online(monkeypatch):
    """Downloads allowed for this test (conftest forbids them for the whole session)."""
    monkeypatch.delenv(OFFLINE_ENV, raising=False)


def served_weights(folder: Path, state: dict, digest_prefix: str | None = None) -> WeightsEnum:
    """A torchvision weights entry whose URL is a local file:// path named like torchvision's
    files, `<name>-<first 8 hex digits of its sha256>.pth` (or a wrong prefix, to fail the check)."""
    folder.mkdir(parents=True, exist_ok=True)
    staging = folder / "staging.pth"
    torch.save(state, staging)
    prefix = digest_prefix or hashlib.sha256(staging.read_bytes()).hexdigest()[:8]
    served = folder / f"resnet18-{prefix}.pth"
    staging.rename(served)
    return WeightsEnum("ServedWeights", {"TEST": Weights(url=served.as_uri(), transforms=None, meta={})}).TEST


def seeded_trunk_state(seed: int) -> dict:
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        return resnet18_trunk().state_dict()


def test_offline_mode_reads_the_flag_and_the_environment(monkeypatch):
    monkeypatch.setenv(OFFLINE_ENV, "1")
    assert offline_mode()
    monkeypatch.setenv(OFFLINE_ENV, "0")
    assert not offline_mode() and offline_mode(True)


def test_download_through_torchvision_into_the_hub_cache(tmp_path, hub_dir, online):
    weights = served_weights(tmp_path / "server", seeded_trunk_state(7))
    path = weights_file(weights, None, "test", "--weights")
    assert path == hub_path(weights) and path.parent == hub_dir / "checkpoints" and path.is_file()
    assert (tmp_path / "server" / path.name).read_bytes() == path.read_bytes()
    assert weights_file(weights, None, "test", "--weights", offline=True) == path  # cached: no download needed


def test_downloaded_imagenet_weights_make_the_encoder(tmp_path, hub_dir, online, monkeypatch):
    monkeypatch.setattr(encoders, "IMAGENET_WEIGHTS", served_weights(tmp_path / "server", seeded_trunk_state(5)))
    encoder = load_encoder("imagenet", input_size=32)
    assert encoder.identity.startswith("resnet18/imagenet1k_v1/")
    pixels = np.random.default_rng(0).integers(0, 256, (2, 32, 32, 3), dtype=np.uint8)
    expected = load_encoder("random", seed=5, input_size=32)
    np.testing.assert_allclose(encoder.encode(pixels), expected.encode(pixels), rtol=1e-5, atol=1e-6)


def test_offline_never_downloads(tmp_path, hub_dir, monkeypatch):
    weights = served_weights(tmp_path / "server", seeded_trunk_state(1))
    monkeypatch.setenv(OFFLINE_ENV, "1")
    with pytest.raises(InputError) as error:
        weights_file(weights, None, "test", "--weights")
    assert "downloads are off" in str(error.value) and str(hub_path(weights)) in str(error.value)
    monkeypatch.delenv(OFFLINE_ENV)
    with pytest.raises(InputError, match="downloads are off"):
        weights_file(weights, None, "test", "--weights", offline=True)
    assert not hub_path(weights).exists()


def test_failed_downloads_name_the_file_and_leave_nothing(tmp_path, hub_dir, online):
    corrupt = served_weights(tmp_path / "server", seeded_trunk_state(2), digest_prefix="00000000")
    with pytest.raises(InputError) as error:
        weights_file(corrupt, None, "test", "--weights")
    message = str(error.value)
    assert "could not download" in message and "--weights FILE" in message and corrupt.url in message
    assert not hub_path(corrupt).exists()
    missing = WeightsEnum("Missing", {"TEST": Weights(url=(tmp_path / "nowhere-12345678.pth").as_uri(),
                                                      transforms=None, meta={})}).TEST
    with pytest.raises(InputError, match="could not download"):
        weights_file(missing, None, "test", "--weights")


def test_a_given_file_must_exist(tmp_path):
    weights = served_weights(tmp_path / "server", seeded_trunk_state(3))
    with pytest.raises(InputError, match="weights not found .the file given with --weights"):
        weights_file(weights, tmp_path / "absent.pth", "test", "--weights")
