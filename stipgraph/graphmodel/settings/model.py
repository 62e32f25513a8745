"""The switches of the crossing networks (the paper's ablations and a few of ours) as one dataclass, and
the check every model's config class gets: which fields a user may set."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from stipgraph.graphmodel.settings.config import (
    DERIVED,
    SIZE,
    check_choices,
    check_positive,
    config_from_dict,
    config_to_dict,
    fields_with,
    setting,
)
from stipgraph.protocols import AUX_NAMES

GRAPH_TYPES = ("star", "fully_connected")
FULLY_CONNECTED_EDGES = ("learned", "uniform")
FEATURE_SETS = ("pedestrian_only", "with_context", "with_object_class")
TEMPORAL_POOLS = ("mean", "last")
FUTURE_HEADS = ("gru", "switching")
ADJACENCY_NORMS = ("none", "row")
PEDESTRIAN_INPUTS = ("all", "appearance")


def settable_fields(config_class: type) -> tuple[str, ...]:
    """The fields of a model config class a user may set (`--set`, `architecture`): all but the DERIVED ones."""
    derived = set(fields_with(config_class, DERIVED))
    return tuple(f.name for f in dataclasses.fields(config_class) if f.name not in derived)


def architecture_config(config_class: type, name: str, architecture: dict[str, Any], facts: dict[str, Any],
                        horizon_frames: int) -> Any:
    """`config_class.for_run(...)`, after refusing settings the class does not have (ValueError naming them)."""
    unknown = sorted(set(architecture) - set(settable_fields(config_class)))
    if unknown:
        settable = ", ".join(settable_fields(config_class)) or "none"
        raise ValueError(f"model {name} has no setting {', '.join(unknown)} (its settings: {settable})")
    return config_class.for_run(name, dict(architecture), facts, horizon_frames)


@dataclass
class ModelConfig:
    """Everything a crossing network (`models.graph`, `models.sequence`) needs to rebuild itself from a checkpoint.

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
    node). `model` is the registry name: graph, concat (in the same class), gru_boxes or cnn1d.

    `future_head` "switching" (horizon-aware, not in the paper) reads the future as a two-state
    process: with s = sigmoid(the observed head at the last observed frame), the probability of
    crossing at future frame k is s * P(no stop by k) + (1 - s) * P(a start by k), each step's
    start and stop hazards read from the prediction GRU's state; "gru" is the paper's head.
    `wide` (not in the paper) adds a small MLP's reading of the window's box-motion summary
    (`models.summary`, boosted_switching's recogniser features), standardised by train-split
    statistics, with its own weight decay and learning rate, to the switching head's now, start and
    stop logits, or to every future logit of the paper's head. `wide_start` (with `wide` and the
    switching head) adds a second such MLP that reads the summary beside the standardised scene
    context of the window's last frame and shifts the start logit alone, the inputs of
    boosted_switching's start expert. `wide_observed` (with `wide` and the switching head) adds the
    first MLP's now shift to every observed frame's crossing logit too, read from the window up to that
    frame, so the MLP learns to recognise crossing from every observed frame, as the observed head does.
    `pedestrian_inputs` "appearance" (with `--appearance`) has the pedestrian node read the appearance
    columns alone (the flags and known columns ending the pedestrian input, `appearance_width` of them), as
    the paper's node reads the crop alone: the box then enters through the motion inputs (if on), the
    spatial vectors and the edges.
    """

    pedestrian_dim: int = setting(roles=(DERIVED,))
    context_dim: int = setting(roles=(DERIVED,))
    object_dim: int = setting(roles=(DERIVED,))
    spatial_dim: int = setting(8, roles=(DERIVED,))
    model: str = setting("graph", roles=(DERIVED,))
    hidden_size: int = setting(64, roles=(SIZE,))  # node states, embeddings and every GRU
    edge_dim: int = setting(32, roles=(SIZE,))  # the common space of P[v_a, s] and Q v_o
    graph_layers: int = 2  # paper: 2 (ablation 0..3)
    shared_graph_weights: bool = True  # paper: one W for all layers
    adjacency_norm: str = setting("row", choices=ADJACENCY_NORMS)  # row: D^-1 A (rows sum to 1); none: the paper's A as written
    graph_type: str = setting("star", choices=GRAPH_TYPES)  # star | fully_connected
    fully_connected_edges: str = setting("learned", choices=FULLY_CONNECTED_EDGES)  # graph_type fully_connected
    temporal: bool = True  # False: no GRU anywhere (paper ablation "no temporal")
    temporal_pool: str = setting("last", choices=TEMPORAL_POOLS)  # mean | last: how temporal=False pools frames for the future
    pedestrian_gru: bool = True  # False: paper ablation "no ped GRU"
    context_gru: bool = False  # True: paper ablation "add ctxt GRU" (over aggregated object nodes)
    features: str = setting("with_context", choices=FEATURE_SETS)  # pedestrian_only | with_context | with_object_class
    n_object_classes: int = setting(0, roles=(DERIVED,))  # class vocabulary of the cache (features with_object_class)
    horizon_frames: int = setting(30, roles=(DERIVED, SIZE))  # K, future logits per window
    aux_names: tuple[str, ...] = setting(AUX_NAMES, roles=(DERIVED,))
    dropout: float = 0.1
    cnn_layers: int = setting(3, roles=(SIZE,))  # cnn1d: dilated convolutions (dilation 1, 2, 4, ...)
    cnn_kernel: int = setting(3, roles=(SIZE,))  # cnn1d: kernel size in frames
    future_head: str = setting("gru", choices=FUTURE_HEADS)  # gru: one logit per prediction-GRU step; switching: see below
    box_motion: bool = False  # True: derived box motion (model.box_motion) joins the pedestrian input
    ego_motion: bool = False  # True: ego-compensated lateral motion (layers.ego_motion) joins the pedestrian input
    pedestrian_skip: bool = False  # True: the pedestrian's pre-graph state joins the aggregating GRU's input
    node_dropout: float = 0.0  # training only: each object node of a window is dropped with this probability
    neighbour_dropout: float = 0.0  # training only: a window's context node and objects all dropped, this probability
    input_noise: float = 0.0  # training only: std of Gaussian noise on the standardised inputs
    wide: bool = False  # True: the window's box-motion summary shifts the future head's logits
    wide_hidden: int = setting(32, roles=(SIZE,))  # wide: hidden units of its small MLP
    wide_weight_decay: float = 0.01  # wide: the Adam weight decay of its parameters (the rest: weight_decay)
    wide_lr_scale: float = 10.0  # wide: its learning rate, a multiple of the rest's
    wide_start: bool = False  # wide: a second MLP, of the summary and the last frame's scene context, shifts the start logit
    wide_observed: bool = False  # wide: its now shift also on every observed frame's logit (that frame's window)
    pedestrian_inputs: str = setting("all", choices=PEDESTRIAN_INPUTS)  # appearance: the node reads the flags alone
    appearance_width: int = setting(0, roles=(DERIVED,))  # appearance columns ending the pedestrian input (--appearance)

    def __post_init__(self) -> None:
        for name in fields_with(type(self), SIZE):
            check_positive(name, getattr(self, name))
        if not 0 <= self.graph_layers <= 8:
            raise ValueError(f"graph_layers must be in 0..8, not {self.graph_layers}")
        check_choices(self)
        if self.features == "with_object_class" and self.n_object_classes < 1:
            raise ValueError("features with_object_class needs n_object_classes >= 1 (the cache's class list)")
        if self.model == "concat" and self.features == "pedestrian_only":
            raise ValueError("model concat concatenates context and objects; features pedestrian_only leaves none")
        if self.context_gru and (self.model != "graph" or not self.temporal or self.features == "pedestrian_only"):
            raise ValueError("context_gru needs model graph, temporal and object nodes (features not pedestrian_only)")
        if self.future_head == "switching" and (self.model not in ("graph", "concat") or not self.temporal):
            raise ValueError("future_head switching needs model graph or concat with temporal on")
        if (not 0.0 <= self.node_dropout < 1.0 or self.input_noise < 0 or not 0.0 <= self.dropout < 1.0
                or not 0.0 <= self.neighbour_dropout < 1.0):
            raise ValueError("node_dropout, neighbour_dropout and dropout must be in [0, 1), input_noise >= 0")
        if (self.ego_motion or self.pedestrian_skip) and self.model not in ("graph", "concat"):
            raise ValueError("ego_motion and pedestrian_skip need model graph or concat")
        if self.wide and (self.model not in ("graph", "concat") or not self.temporal):
            raise ValueError("wide shifts the future head's logits: it needs model graph or concat with temporal on")
        if self.wide_weight_decay < 0 or self.wide_lr_scale <= 0:
            raise ValueError("wide_lr_scale must be positive, wide_weight_decay >= 0")
        for part, what in (("wide_start", "shifts the switching head's start logit in the wide path"),
                           ("wide_observed", "adds the wide path's now shift to the observed frames' logits")):
            if getattr(self, part) and not (self.wide and self.future_head == "switching"):
                raise ValueError(f"{part} {what}: it needs wide and future_head switching")
        if self.pedestrian_inputs == "appearance" and (self.appearance_width < 1
                                                        or self.model not in ("graph", "concat")):
            raise ValueError("pedestrian_inputs appearance has the pedestrian node read the appearance flags alone: "
                             "it needs --appearance orientation or all, and model graph or concat")

    @classmethod
    def for_run(cls, name: str, architecture: dict[str, Any], facts: dict[str, Any], horizon_frames: int) -> ModelConfig:
        """The network of registry entry `name` with `architecture` switches on data of `facts`
        (the cache's pedestrian/context/object dims and the class count)."""
        features = architecture.get("features", cls.features)
        return cls(
            pedestrian_dim=int(facts["pedestrian_dim"]),
            context_dim=int(facts["context_dim"]),
            object_dim=int(facts["object_dim"]),
            model=name,
            horizon_frames=int(horizon_frames),
            n_object_classes=int(facts.get("n_object_classes", 0)) if features == "with_object_class" else 0,
            appearance_width=int(facts.get("appearance_width", 0)),
            **architecture,
        )

    def to_dict(self) -> dict[str, Any]:
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "ModelConfig":
        return config_from_dict(cls, data)


