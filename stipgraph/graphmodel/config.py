"""Stage-two configurations (model, training, evaluation) as dataclasses <-> plain dicts."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from stipgraph.graphmodel.windows import PROTOCOLS, SUBSETS

NEURAL_MODELS = ("graph", "concat", "gru_boxes", "cnn1d")
"""Built by `model.build_model`: graph (the paper), concat (no graph, pooled objects), gru_boxes
(a GRU on the pedestrian features alone), cnn1d (a 1D temporal CNN, K future logits directly)."""
CLASSICAL_MODELS = ("constant_velocity", "boosted", "boosted_switching")
"""Fitted by `baselines.run_classical`: box extrapolation + logistic regression, gradient boosting."""
MODELS = NEURAL_MODELS + CLASSICAL_MODELS
GRAPH_TYPES = ("star", "fully_connected")
FULLY_CONNECTED_EDGES = ("learned", "uniform")
FEATURE_SETS = ("pedestrian_only", "with_context", "with_object_class")
TEMPORAL_POOLS = ("mean", "last")
FUTURE_HEADS = ("gru", "switching")
SWITCHING_LOSSES = ("mixed", "teacher")
SPLITS = ("train", "val", "test")
ADJACENCY_NORMS = ("none", "row")
DEFAULT_OBS_FRAMES = {"paper": 30, "benchmark": 16}
RESIDENT_MB = 1024.0
"""Default memory budget for track arrays: a split whose tracks fit is held whole; a larger one
streams from the cache through a bounded least-recently-used store (`samples.SampleSet`)."""
AUX_NAMES = ("action", "look", "nod", "hand_gesture", "reaction")
"""Auxiliary behaviour targets, binarised: walking, looking, nodding, any gesture, any reaction."""

_PATH_FIELDS = {"cache", "out", "checkpoint", "json_out", "init", "reliability_out"}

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


def _check_choice(name: str, value: Any, choices: tuple) -> None:
    if value not in choices:
        raise ValueError(f"{name} must be one of {choices}, not {value!r}")


ARCHITECTURE_FIELDS = (
    "model", "hidden_size", "edge_dim", "graph_layers", "shared_graph_weights", "adjacency_norm", "graph_type",
    "fully_connected_edges", "temporal", "temporal_pool", "pedestrian_gru", "context_gru", "features", "dropout",
    "cnn_layers", "cnn_kernel", "future_head", "box_motion", "node_dropout", "input_noise",
)
"""Fields `TrainConfig` and `ModelConfig` share; `ModelConfig.from_train` copies them."""


@dataclass
class ModelConfig:
    """Everything `model.build_model` needs to rebuild a network from a checkpoint.

    The switches are the paper's ablations (Table: graph design; Table: features), all of one
    `GraphIntentModel`: `graph_layers` 0..3 (0: no convolution, the pedestrian and context rows
    of X are read out as they are, so objects and edges take no part and are not built),
    `shared_graph_weights`, `graph_type` (star, or
    fully connected: every pair of real nodes joined; `fully_connected_edges` learned = the star's
    edge function sigmoid(ReLU(P[x_i, s_ij]) . ReLU(Q x_j)) applied to every ordered pair of
    non-pedestrian nodes and symmetrised, s_ij the spatial vector of node j's box against node
    i's (the context node's box is the whole image); uniform = weight 1 on those pairs; the
    pedestrian's edges stay the star's either way), `temporal` (False: per-frame MLPs instead of
    every GRU, pooled over frames by `temporal_pool`, K future logits from one linear layer),
    `pedestrian_gru` (False: the pedestrian node is its per-frame embedding), `context_gru`
    (True: an extra GRU over the masked mean of the refined object nodes joins the aggregating
    GRU's input), `features` (pedestrian_only: no context node, no objects; with_context: the
    paper's; with_object_class: plus a learned embedding of each object's class id added to its
    node). `model` picks concat, gru_boxes or cnn1d instead of the graph (see NEURAL_MODELS).

    `future_head` "switching" (horizon-aware, not in the paper) reads the future as a two-state
    process: with s = sigmoid(the observed head at the last observed frame), the probability of
    crossing at future frame k is s * P(no stop by k) + (1 - s) * P(a start by k), each step's
    start and stop hazards read from the prediction GRU's state; "gru" is the paper's head.
    """

    pedestrian_dim: int
    context_dim: int
    object_dim: int
    spatial_dim: int = 8
    model: str = "graph"
    hidden_size: int = 64  # node states, embeddings and every GRU
    edge_dim: int = 32  # the common space of P[v_a, s] and Q v_o
    graph_layers: int = 2  # paper: 2 (ablation 0..3)
    shared_graph_weights: bool = True  # paper: one W for all layers
    adjacency_norm: str = "row"  # row: D^-1 A (rows sum to 1); none: the paper's A as written
    graph_type: str = "star"  # star | fully_connected
    fully_connected_edges: str = "learned"  # learned | uniform (graph_type fully_connected)
    temporal: bool = True  # False: no GRU anywhere (paper ablation "no temporal")
    temporal_pool: str = "last"  # mean | last: how temporal=False pools frames for the future
    pedestrian_gru: bool = True  # False: paper ablation "no ped GRU"
    context_gru: bool = False  # True: paper ablation "add ctxt GRU" (over aggregated object nodes)
    features: str = "with_context"  # pedestrian_only | with_context | with_object_class
    n_object_classes: int = 0  # class vocabulary of the cache (features with_object_class)
    horizon_frames: int = 30  # K, future logits per window
    aux_names: tuple[str, ...] = AUX_NAMES
    dropout: float = 0.1
    cnn_layers: int = 3  # cnn1d: dilated convolutions (dilation 1, 2, 4, ...)
    cnn_kernel: int = 3  # cnn1d: kernel size in frames
    future_head: str = "gru"  # gru: one logit per prediction-GRU step; switching: see below
    box_motion: bool = False  # True: derived box motion (model.box_motion) joins the pedestrian input
    node_dropout: float = 0.0  # training only: each object node of a window is dropped with this probability
    input_noise: float = 0.0  # training only: std of Gaussian noise on the standardised inputs

    def __post_init__(self) -> None:
        _check_choice("model", self.model, NEURAL_MODELS)
        _check_choice("graph_type", self.graph_type, GRAPH_TYPES)
        _check_choice("fully_connected_edges", self.fully_connected_edges, FULLY_CONNECTED_EDGES)
        _check_choice("features", self.features, FEATURE_SETS)
        _check_choice("temporal_pool", self.temporal_pool, TEMPORAL_POOLS)
        _check_choice("adjacency_norm", self.adjacency_norm, ADJACENCY_NORMS)
        if self.features == "with_object_class" and self.n_object_classes < 1:
            raise ValueError("features with_object_class needs n_object_classes >= 1 (the cache's class list)")
        if self.model == "concat" and self.features == "pedestrian_only":
            raise ValueError("model concat concatenates context and objects; features pedestrian_only leaves none")
        if self.context_gru and (self.model != "graph" or not self.temporal or self.features == "pedestrian_only"):
            raise ValueError("context_gru needs model graph, temporal and object nodes (features not pedestrian_only)")
        _check_choice("future_head", self.future_head, FUTURE_HEADS)
        if self.future_head == "switching" and (self.model not in ("graph", "concat") or not self.temporal):
            raise ValueError("future_head switching needs model graph or concat with temporal on")
        if not 0.0 <= self.node_dropout < 1.0 or self.input_noise < 0 or not 0.0 <= self.dropout < 1.0:
            raise ValueError("node_dropout and dropout must be in [0, 1), input_noise >= 0")
        if self.cnn_layers < 1 or self.cnn_kernel < 1:
            raise ValueError("cnn_layers and cnn_kernel must be positive")

    @classmethod
    def from_train(cls, cfg: "TrainConfig", identity: dict[str, Any], n_object_classes: int = 0) -> "ModelConfig":
        """The model of a resolved `TrainConfig`: cache dims from `identity`, ARCHITECTURE_FIELDS from `cfg`.

        For `gru_boxes` the context and object switches do not apply (pedestrian features only).
        """
        shared = {name: getattr(cfg, name) for name in ARCHITECTURE_FIELDS}
        return cls(
            pedestrian_dim=int(identity["pedestrian_dim"]),
            context_dim=int(identity["context_dim"]),
            object_dim=int(identity["object_dim"]),
            horizon_frames=cfg.horizon_frames,
            n_object_classes=int(n_object_classes) if cfg.features == "with_object_class" else 0,
            **shared,
        )

    def to_dict(self) -> dict[str, Any]:
        return _to_dict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "ModelConfig":
        return _from_dict(cls, data)


def aux_loss_weights(aux_weight: float, aux_weights: dict[str, float] | None,
                     names: tuple[str, ...] = AUX_NAMES) -> tuple[float, ...]:
    """Per-name weights of the auxiliary losses, aligned with `names`, summing to `aux_weight`.

    `aux_weights` holds relative weights by name (a missing name counts 1, None means all
    equal); the total stays `aux_weight`, so that stays the one knob of the auxiliary terms.
    """
    relative = dict(aux_weights or {})
    unknown = sorted(set(relative) - set(names))
    if unknown:
        raise ValueError(f"unknown auxiliary names {unknown}; expected some of {list(names)}")
    values = [float(relative.get(name, 1.0)) for name in names]
    if any(v < 0 for v in values):
        raise ValueError("auxiliary weights must be >= 0")
    total = sum(values)
    return tuple(0.0 for _ in values) if total == 0 else tuple(aux_weight * v / total for v in values)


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
    adjacency_norm: str = "row"  # see ModelConfig for this and the switches below
    graph_type: str = "star"
    fully_connected_edges: str = "learned"
    temporal: bool = True
    temporal_pool: str = "last"
    pedestrian_gru: bool = True
    context_gru: bool = False
    features: str = "with_context"
    dropout: float = 0.1
    cnn_layers: int = 3
    cnn_kernel: int = 3
    future_head: str = "gru"
    box_motion: bool = False
    node_dropout: float = 0.0
    input_noise: float = 0.0
    init: Path | None = None  # a trained (concat) run directory or model.pt: `model.initialise_from`
    aux_weight: float = 0.2  # total weight of the auxiliary behaviour losses
    aux_weights: dict[str, float] | None = None  # relative weight per AUX_NAMES name; see aux_loss_weights
    observed_weight: float = 0.5  # weight of the observed-frame crossing loss
    onset_weight: float = 1.0  # future loss weight of onset windows (not crossing at the last observed frame)
    switching_loss: str = "mixed"  # future_head switching: mixed (BCE of the mixture) | teacher (per branch)
    gate_stride_frames: int = 3  # boosted_switching, paper protocol: stride of the train windows fitting its recogniser
    gate_bags: int = 5  # boosted_switching: recogniser estimators, each on a bootstrap sample of the train videos
    grad_clip: float = 5.0
    patience: int = 5  # early stopping: epochs without a better val score (0: never stop early)
    lr_schedule: str = "cosine"  # cosine | plateau | none
    min_lr: float = 0.0
    resume: bool = False  # continue RUN/last.pt
    resident_mb: float = RESIDENT_MB  # hold a split's tracks when they fit, else stream them (samples.SampleSet)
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
                            ("epochs", self.epochs), ("batch_size", self.batch_size),
                            ("gate_stride_frames", self.gate_stride_frames), ("gate_bags", self.gate_bags)):
            if value < 1:
                raise ValueError(f"{name} must be positive, not {value}")
        _check_choice("switching_loss", self.switching_loss, SWITCHING_LOSSES)
        if self.onset_weight <= 0:
            raise ValueError(f"onset_weight must be positive, not {self.onset_weight}")
        if self.resident_mb < 0:
            raise ValueError(f"resident_mb must be >= 0 (0: no limit), not {self.resident_mb}")
        if self.adjacency_norm not in ADJACENCY_NORMS:
            raise ValueError(f"adjacency_norm must be one of {ADJACENCY_NORMS}, not {self.adjacency_norm!r}")
        if not 0 <= self.graph_layers <= 8:
            raise ValueError(f"graph_layers must be in 0..8, not {self.graph_layers}")
        for name, choices in (("graph_type", GRAPH_TYPES), ("fully_connected_edges", FULLY_CONNECTED_EDGES),
                              ("features", FEATURE_SETS), ("temporal_pool", TEMPORAL_POOLS),
                              ("future_head", FUTURE_HEADS)):
            _check_choice(name, getattr(self, name), choices)
        aux_loss_weights(self.aux_weight, self.aux_weights)
        return dataclasses.replace(self, obs_frames=obs, horizon_frames=horizon, cache=Path(self.cache),
                                   out=Path(self.out), init=None if self.init is None else Path(self.init))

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
    reliability_out: Path | None = None  # reliability diagram PNG, before/after calibration
    resident_mb: float = RESIDENT_MB  # see TrainConfig
    batch_size: int = 256
    device: str = "cpu"
    num_threads: int = 2

    def to_dict(self) -> dict[str, Any]:
        return _to_dict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "EvalConfig":
        return _from_dict(cls, data)
