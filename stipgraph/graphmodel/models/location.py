"""The location-centric graph model: per-frame ego-view centre + peripheral node tensors -> trapezoid logits.

Per observed frame a star graph: node 0 is the ego view (the frame context feature, the hidden
state of a GRU over the observed frames), nodes 1..N every pedestrian / object of the frame
(padded and masked). Edge weight w_i = sigmoid(<f(c), g(o_i)>), f and g linear maps of the
centre state and of the node embedding into a common E-dimensional space (Liu et al., III-A
"Location-Centric Prediction"; linear, not ReLU'd, so weights span (0, 1)). Two graph
convolutions Z = A X W share one W; the refined centre node runs through an aggregating GRU
whose last state seeds a prediction GRU unrolled for K future frames. Each step gives two
logits: "the trapezoid is occupied at frame k" and "it is occupied at some frame 1..k"; the
window's label (occupied within the horizon K) is the second at step K.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import nn
from torch.nn import functional as F

from stipgraph.graphmodel.settings.config import DERIVED, config_from_dict, config_to_dict, setting
from stipgraph.graphmodel.settings.model import ADJACENCY_NORMS
from stipgraph.graphmodel.models.layers import normalise_adjacency

LOCATION_OUTPUT_KEYS = ("frame_logits", "cumulative_logits", "edge_weights")
LOCATION_FEATURE_STATS = ("context", "nodes")
"""Inputs standardised inside the model by train-split mean/std buffers."""


@dataclass
class LocationModelConfig:
    """Everything `LocationGraphModel` needs to rebuild itself from a checkpoint."""

    context_dim: int = setting(roles=(DERIVED,))
    node_dim: int = setting(roles=(DERIVED,))
    hidden_size: int = 64  # node states, embeddings and every GRU
    edge_dim: int = 32  # E, the common space of f(centre) and g(node)
    graph_layers: int = 2
    shared_graph_weights: bool = True
    adjacency_norm: str = "row"  # row: D^-1 A; none: A as written
    horizon_frames: int = setting(30, roles=(DERIVED,))  # K
    dropout: float = 0.1

    def __post_init__(self) -> None:
        if self.adjacency_norm not in ADJACENCY_NORMS:
            raise ValueError(f"adjacency_norm must be one of {ADJACENCY_NORMS}, not {self.adjacency_norm!r}")
        if not 0 <= self.graph_layers <= 8:
            raise ValueError(f"graph_layers must be in 0..8, not {self.graph_layers}")
        if min(self.context_dim, self.node_dim, self.hidden_size, self.edge_dim, self.horizon_frames) < 1:
            raise ValueError("dimensions and horizon_frames must be positive")

    @classmethod
    def for_run(cls, name: str, architecture: dict[str, Any], facts: dict[str, Any],
                horizon_frames: int) -> LocationModelConfig:
        """The network with `architecture` switches on data of `facts` (context and node dims)."""
        return cls(context_dim=int(facts["context_dim"]), node_dim=int(facts["node_dim"]),
                   horizon_frames=int(horizon_frames), **architecture)

    def to_dict(self) -> dict[str, Any]:
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> LocationModelConfig:
        return config_from_dict(cls, data)


def star_adjacency(edge_weights: torch.Tensor, node_mask: torch.Tensor) -> torch.Tensor:
    """Star adjacency centred on node 0: edge_weights (B, T, N), node_mask (B, T, N) -> (B, T, N+1, N+1).

    A[0, j] = A[j, 0] = w_j and A[j, j] = 1 for real nodes j >= 1, A[0, 0] = 1; a padded node's
    row and column are zero (diagonal included).
    """
    if edge_weights.shape != node_mask.shape:
        raise ValueError(f"node_mask {tuple(node_mask.shape)} does not fit edge_weights {tuple(edge_weights.shape)}")
    mask = node_mask.to(edge_weights.dtype)
    weights = F.pad(edge_weights * mask, (1, 0))  # (B, T, N+1), entry 0 is 0
    diagonal = F.pad(mask, (1, 0), value=1.0)  # (B, T, N+1)
    centre = torch.zeros_like(weights)
    centre[..., 0] = 1.0
    star = centre.unsqueeze(-1) * weights.unsqueeze(-2)  # (B, T, N+1, N+1): row 0
    return torch.diag_embed(diagonal) + star + star.transpose(-1, -2)


class LocationGraphModel(nn.Module):
    """Centre GRU over context -> inner-product star graph of the frame's nodes -> aggregating and prediction GRUs."""

    def __init__(self, config: LocationModelConfig):
        super().__init__()
        self.config = config
        hidden, edge = config.hidden_size, config.edge_dim
        dims = {"context": config.context_dim, "nodes": config.node_dim}
        for name in LOCATION_FEATURE_STATS:
            self.register_buffer(f"{name}_mean", torch.zeros(dims[name]))
            self.register_buffer(f"{name}_std", torch.ones(dims[name]))
        self.embed_context = nn.Sequential(nn.Linear(config.context_dim, hidden), nn.ReLU())
        self.embed_node = nn.Sequential(nn.Linear(config.node_dim, hidden), nn.ReLU())
        self.centre_gru = nn.GRU(hidden, hidden, batch_first=True)
        self.edge_centre = nn.Linear(hidden, edge)  # f
        self.edge_node = nn.Linear(hidden, edge)  # g
        n_weights = 1 if config.shared_graph_weights else config.graph_layers
        self.graph_weights = nn.ParameterList(
            [nn.Parameter(torch.empty(hidden, hidden)) for _ in range(n_weights if config.graph_layers else 0)]
        )
        for weight in self.graph_weights:
            nn.init.xavier_uniform_(weight)
        self.dropout = nn.Dropout(config.dropout)
        self.aggregate_gru = nn.GRU(hidden, hidden, batch_first=True)
        self.prediction_gru = nn.GRU(hidden, hidden, batch_first=True)
        self.future_head = nn.Linear(hidden, 2)  # per step: occupied at k, occupied within 1..k

    @torch.no_grad()
    def set_feature_stats(self, stats: dict[str, tuple]) -> None:
        """Store train-split mean/std per input (names in LOCATION_FEATURE_STATS); std < 1e-6 becomes 1."""
        for name in LOCATION_FEATURE_STATS:
            mean, std = (torch.as_tensor(v, dtype=torch.float32) for v in stats[name])
            getattr(self, f"{name}_mean").copy_(mean)
            getattr(self, f"{name}_std").copy_(torch.where(std < 1e-6, torch.ones_like(std), std))

    def _standardise(self, name: str, values: torch.Tensor) -> torch.Tensor:
        return (values - getattr(self, f"{name}_mean")) / getattr(self, f"{name}_std")

    def edge_weights(self, centre: torch.Tensor, nodes: torch.Tensor, node_mask: torch.Tensor) -> torch.Tensor:
        """sigmoid(<f(centre), g(node)>), 0 where padded; centre (B, T, H), nodes (B, T, N, H), mask (B, T, N).

        Returns (B, T, N).
        """
        key = self.edge_centre(centre).unsqueeze(2)  # (B, T, 1, E)
        value = self.edge_node(nodes)  # (B, T, N, E)
        return torch.sigmoid((key * value).sum(-1)) * node_mask.to(value.dtype)

    def forward(
        self, context: torch.Tensor, nodes: torch.Tensor, node_mask: torch.Tensor, horizon_frames: int | None = None
    ) -> dict[str, torch.Tensor]:
        """Raw observed-frame features (standardised here) -> logits; see LOCATION_OUTPUT_KEYS.

        context (B, T, Dc), nodes (B, T, N, Dn), node_mask (B, T, N) bool. Returns frame_logits and
        cumulative_logits (B, K') for K' = `horizon_frames` (<= K) steps, edge_weights (B, T, N).
        """
        horizon = self.config.horizon_frames if horizon_frames is None else horizon_frames
        if not 1 <= horizon <= self.config.horizon_frames:
            raise ValueError(f"horizon_frames must be in 1..{self.config.horizon_frames}, not {horizon}")
        mask = node_mask.bool()
        mask_f = mask.unsqueeze(-1).to(nodes.dtype)  # (B, T, N, 1)
        context = self._standardise("context", context)  # (B, T, Dc)
        nodes = self._standardise("nodes", nodes) * mask_f  # (B, T, N, Dn)

        centre_state, _ = self.centre_gru(self.embed_context(context))  # (B, T, H)
        node_state = self.embed_node(nodes) * mask_f  # (B, T, N, H)
        weights = self.edge_weights(centre_state, node_state, mask)  # (B, T, N)

        graph = torch.cat([centre_state.unsqueeze(2), node_state], dim=2)  # (B, T, N+1, H)
        if self.config.graph_layers:
            adjacency = normalise_adjacency(star_adjacency(weights, mask), self.config.adjacency_norm)
            for layer in range(self.config.graph_layers):
                weight = self.graph_weights[0 if self.config.shared_graph_weights else layer]
                graph = adjacency @ graph @ weight  # (B, T, N+1, H)
                if layer < self.config.graph_layers - 1:
                    graph = F.relu(graph)
        refined = graph[:, :, 0]  # (B, T, H)

        _, last = self.aggregate_gru(self.dropout(refined))  # (1, B, H)
        seed = last.transpose(0, 1).expand(-1, horizon, -1)  # (B, K', H)
        future, _ = self.prediction_gru(seed.contiguous(), last)  # (B, K', H)
        logits = self.future_head(self.dropout(future))  # (B, K', 2)
        return {"frame_logits": logits[..., 0], "cumulative_logits": logits[..., 1], "edge_weights": weights}
