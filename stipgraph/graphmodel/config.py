"""Stage-two configurations (model, training, evaluation) as dataclasses <-> plain dicts."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from stipgraph.graphmodel.windows import PROTOCOLS, SUBSETS

MODELS = ("graph",)
SPLITS = ("train", "val", "test")
ADJACENCY_NORMS = ("none", "row")
DEFAULT_OBS_FRAMES = {"paper": 30, "benchmark": 16}
AUX_NAMES = ("action", "look", "nod", "hand_gesture", "reaction")
"""Auxiliary behaviour targets, binarised: walking, looking, nodding, any gesture, any reaction."""

_PATH_FIELDS = {"cache", "out", "checkpoint", "json_out"}

C = TypeVar("C")


def _to_dict(cfg) -> dict[str, Any]:
    out = {}
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if isinstance(value, Path):
            value = str(value)
        elif isinstance(value, tuple):
            value = list(value)
        out[f.name] = value
    return out


def _from_dict(cls: type[C], data: dict[str, Any]) -> C:
    names = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ValueError(f"unknown {cls.__name__} fields: {', '.join(unknown)}")
    kwargs = {}
    for name, value in data.items():
        if name in _PATH_FIELDS and value is not None:
            value = Path(value)
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[name] = value
    return cls(**kwargs)


@dataclass
class ModelConfig:
    """Everything `GraphIntentModel` needs to rebuild itself from a checkpoint."""

    pedestrian_dim: int
    context_dim: int
    object_dim: int
    spatial_dim: int = 8
    hidden_size: int = 64  # node states, embeddings and every GRU
    edge_dim: int = 32  # the common space of P[v_a, s] and Q v_o
    graph_layers: int = 2  # paper: 2 (ablation 0..3)
    shared_graph_weights: bool = True  # paper: one W for all layers
    adjacency_norm: str = "row"  # row: D^-1 A (rows sum to 1); none: the paper's A as written
    horizon_frames: int = 30  # K, future logits per window
    aux_names: tuple[str, ...] = AUX_NAMES
    dropout: float = 0.1

    def to_dict(self) -> dict[str, Any]:
        return _to_dict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "ModelConfig":
        return _from_dict(cls, data)


@dataclass
class TrainConfig:
    """`stipgraph train`: a cache, a run directory and the training recipe."""

    cache: Path
    out: Path
    model: str = "graph"
    protocol: str = "paper"
    subset: str = "beh"
    obs_frames: int | None = None  # None: 30 (paper) or 16 (benchmark)
    horizon_frames: int = 30  # paper protocol; the benchmark predicts one label (K = 1)
    stride_frames: int = 10  # paper windows
    seed: int = 0
    epochs: int = 15
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 1e-4
    hidden_size: int = 64
    edge_dim: int = 32
    graph_layers: int = 2
    shared_graph_weights: bool = True
    adjacency_norm: str = "row"  # see ModelConfig
    dropout: float = 0.1
    aux_weight: float = 0.2  # weight of the auxiliary behaviour losses
    observed_weight: float = 0.5  # weight of the observed-frame crossing loss
    grad_clip: float = 5.0
    device: str = "cpu"
    num_threads: int = 2
    progress: bool = True

    def resolved(self) -> "TrainConfig":
        """A validated copy with protocol defaults filled in (obs_frames; horizon 1 for benchmark)."""
        if self.model not in MODELS:
            raise ValueError(f"model must be one of {MODELS}, not {self.model!r}")
        if self.protocol not in PROTOCOLS:
            raise ValueError(f"protocol must be one of {PROTOCOLS}, not {self.protocol!r}")
        if self.subset not in SUBSETS:
            raise ValueError(f"subset must be one of {SUBSETS}, not {self.subset!r}")
        obs = DEFAULT_OBS_FRAMES[self.protocol] if self.obs_frames is None else self.obs_frames
        horizon = 1 if self.protocol == "benchmark" else self.horizon_frames
        for name, value in (("obs_frames", obs), ("horizon_frames", horizon), ("stride_frames", self.stride_frames),
                            ("epochs", self.epochs), ("batch_size", self.batch_size)):
            if value < 1:
                raise ValueError(f"{name} must be positive, not {value}")
        if self.adjacency_norm not in ADJACENCY_NORMS:
            raise ValueError(f"adjacency_norm must be one of {ADJACENCY_NORMS}, not {self.adjacency_norm!r}")
        if not 0 <= self.graph_layers <= 8:
            raise ValueError(f"graph_layers must be in 0..8, not {self.graph_layers}")
        return dataclasses.replace(self, obs_frames=obs, horizon_frames=horizon, cache=Path(self.cache),
                                   out=Path(self.out))

    def to_dict(self) -> dict[str, Any]:
        return _to_dict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "TrainConfig":
        return _from_dict(cls, data)


@dataclass
class EvalConfig:
    """`stipgraph eval`: a cache, a run directory, a split; None fields come from the run."""

    cache: Path
    checkpoint: Path  # the run directory (config.json + model.pt), or model.pt itself
    split: str = "val"
    horizon_frames: int | None = None  # None: the model's horizon
    protocol: str | None = None  # None: the run's
    subset: str | None = None  # None: the run's
    stride_frames: int | None = None  # None: the run's (paper windows)
    json_out: Path | None = None
    batch_size: int = 256
    device: str = "cpu"
    num_threads: int = 2

    def to_dict(self) -> dict[str, Any]:
        return _to_dict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "EvalConfig":
        return _from_dict(cls, data)
