"""Weights (ImageNet, a seed, or a `stipgraph pretrain` checkpoint) -> frozen ResNet-18 image encoders (512-d)."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torchvision.models import ResNet18_Weights, resnet18

from stipgraph.errors import InputError
from stipgraph.extract.weights import hub_path
from stipgraph.extract.weights import weights_file as weights_file_for

FEATURE_DIM = 512
"""Width of ResNet-18's pooled feature (the input of its classifier, which is removed)."""

IMAGENET_WEIGHTS = ResNet18_Weights.IMAGENET1K_V1
"""The ImageNet weights of `--encoder imagenet` (torchvision's entry: its URL, file name and hash)."""
IMAGENET_FILE = "resnet18-f37072fd.pth"
"""File name torchvision gives the ImageNet weights in the torch hub cache (`ResNet18_Weights.IMAGENET1K_V1`)."""

ROLES = ("appearance", "mask")
"""The two encoders of the paper: pedestrian crops and union-box binary masks."""


def imagenet_preprocessing(input_size: int | None = None) -> dict[str, Any]:
    """Preprocessing taken from `ResNet18_Weights.IMAGENET1K_V1.transforms()`, as a JSON-able dict.

    Crops arrive already framed (pedestrian box with margin, union box), so they are resized
    straight to `input_size` x `input_size` (default: the weights' crop size) instead of the
    weights' resize-then-centre-crop; mean and std are the weights'.
    """
    transforms = ResNet18_Weights.IMAGENET1K_V1.transforms()
    crop_size = int(transforms.crop_size[0])
    return {
        "source": "torchvision ResNet18_Weights.IMAGENET1K_V1.transforms()",
        "input_size": int(input_size or crop_size),
        "resize": "direct to input_size x input_size",
        "interpolation": str(transforms.interpolation.value),
        "antialias": bool(transforms.antialias),
        "mean": [float(v) for v in transforms.mean],
        "std": [float(v) for v in transforms.std],
        "weights_resize_size": int(transforms.resize_size[0]),
        "weights_crop_size": crop_size,
    }


@dataclass
class Encoder:
    """A frozen ResNet-18 trunk (classifier removed) with its preprocessing and identity."""

    module: nn.Module
    identity: str  # e.g. resnet18/imagenet1k_v1/f37072fd, resnet18/random/seed0
    weights: str  # the weights file and its SHA-256, or how they were made
    preprocessing: dict[str, Any]
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    feature_dim: int = FEATURE_DIM

    def __post_init__(self) -> None:
        self.module.to(self.device)
        self.module.eval()  # frozen: batch norm uses its running statistics
        self.module.requires_grad_(False)  # frozen: no parameter ever receives a gradient
        shape = (1, 3, 1, 1)
        self._mean = torch.tensor(self.preprocessing["mean"], dtype=torch.float32, device=self.device).view(shape)
        self._std = torch.tensor(self.preprocessing["std"], dtype=torch.float32, device=self.device).view(shape)

    @property
    def input_size(self) -> int:
        return int(self.preprocessing["input_size"])

    def encode(self, images: np.ndarray | torch.Tensor) -> np.ndarray:
        """Features `(B, 512)` float32 of images `(B, H, W, 3)`: uint8 in 0..255, or float in 0..1.

        Images of another size than `input_size` are resized (bilinear, antialiased) first.
        """
        batch = torch.as_tensor(np.asarray(images) if not isinstance(images, torch.Tensor) else images)
        if batch.ndim != 4 or batch.shape[-1] != 3:
            raise ValueError(f"expected images (B, H, W, 3), got shape {tuple(batch.shape)}")
        if batch.shape[0] == 0:
            return np.zeros((0, self.feature_dim), np.float32)
        with torch.inference_mode():  # frozen: no autograd graph is built
            x = batch.to(self.device).permute(0, 3, 1, 2).float()  # (B, 3, H, W)
            if batch.dtype == torch.uint8:
                x = x / 255.0
            size = self.input_size
            if x.shape[-2:] != (size, size):
                x = F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False, antialias=True)
            x = (x - self._mean) / self._std
            features = self.module(x)  # (B, 512)
        return features.float().cpu().numpy()


def resnet18_trunk() -> nn.Module:
    """ResNet-18 with random weights and its classifier replaced by identity: `(B, 3, H, W) -> (B, 512)`."""
    model = resnet18(weights=None)  # never weights=...: that would download
    model.fc = nn.Identity()  # (B, 512) pooled features
    return model


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _torch_load(path: Path) -> Any:
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises many types for a corrupt or foreign file
        raise InputError(f"cannot read as a torch weights file ({type(error).__name__}: {error})", path) from None


def _load_trunk_state(model: nn.Module, state: Any, path: Path, record: str | None) -> None:
    if not isinstance(state, dict):
        raise InputError(f"expected a state_dict, found {type(state).__name__}", path, record)
    state = {k: v for k, v in state.items() if not str(k).startswith("fc.")}
    expected = set(model.state_dict())
    missing, unexpected = sorted(expected - set(state)), sorted(set(state) - expected)
    if missing or unexpected:
        raise InputError(
            f"not a ResNet-18 state_dict: {len(missing)} missing keys {missing[:3]}, "
            f"{len(unexpected)} unexpected keys {unexpected[:3]}",
            path,
            record,
        )
    try:
        model.load_state_dict(state)
    except RuntimeError as error:
        first = str(error).strip().splitlines()[-1].strip()
        raise InputError(f"not a ResNet-18 state_dict: {first}", path, record) from None


def imagenet_weights_path() -> Path:
    """Where the ImageNet ResNet-18 weights are looked for (and downloaded to) when no file is given."""
    return hub_path(IMAGENET_WEIGHTS)


def load_encoder(
    kind: str | Path,
    weights_file: str | Path | None = None,
    role: str = "appearance",
    seed: int = 0,
    input_size: int | None = None,
    device: str | torch.device = "cpu",
    offline: bool = False,
) -> Encoder:
    """A frozen ResNet-18 encoder.

    `kind` is `imagenet` (weights from `weights_file`, else the torch hub cache, where a missing
    file is downloaded through torchvision unless `offline` or STIPGRAPH_OFFLINE is set), `random`
    (deterministic initialisation from `seed`, for tests), or the path of a checkpoint written
    by `stipgraph pretrain` (`{'appearance': state_dict, 'mask': state_dict, 'config': dict}`),
    of which `role` picks the state_dict.
    """
    if role not in ROLES:
        raise InputError(f"unknown encoder role {role!r}; expected one of {list(ROLES)}")
    device = torch.device(device)
    preprocessing = imagenet_preprocessing(input_size)
    if kind == "random":
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            model = resnet18_trunk()
        return Encoder(model, f"resnet18/random/seed{seed}", f"random init, seed {seed}", preprocessing, device)
    if kind == "imagenet":
        path = weights_file_for(IMAGENET_WEIGHTS, weights_file, "ImageNet ResNet-18", "--weights", offline)
        model = resnet18_trunk()
        _load_trunk_state(model, _torch_load(path), path, None)
        sha = file_sha256(path)
        return Encoder(model, f"resnet18/imagenet1k_v1/{sha[:8]}", f"{path.name} sha256:{sha}", preprocessing, device)
    path = Path(kind)
    if not path.is_file():
        raise InputError(
            "encoder must be 'imagenet', 'random' or a checkpoint file written by stipgraph pretrain; "
            "no such file",
            path,
        )
    checkpoint = _torch_load(path)
    if not isinstance(checkpoint, dict) or role not in checkpoint:
        found = sorted(map(str, checkpoint)) if isinstance(checkpoint, dict) else type(checkpoint).__name__
        raise InputError(f"not a pretrain checkpoint: no {role!r} state_dict (found {found})", path)
    config = checkpoint.get("config") or {}
    if isinstance(config, dict) and isinstance(config.get("preprocessing"), dict):
        preprocessing = {**preprocessing, **config["preprocessing"]}
        if input_size is not None:
            preprocessing["input_size"] = int(input_size)
    model = resnet18_trunk()
    _load_trunk_state(model, checkpoint[role], path, role)
    sha = file_sha256(path)
    return Encoder(model, f"resnet18/pretrain-{role}/{sha[:8]}", f"{path.name}[{role}] sha256:{sha}", preprocessing, device)
