"""The pedestrian-centric spatiotemporal graph model: window input tensors -> crossing logits.

Node order in every per-frame star graph: 0 the pedestrian, 1 the context node, 2.. the
N (padded) objects. See DESIGN.md "The model" and Liu et al. section III. One deviation is a
default that config can undo: the adjacency is row-normalised (`adjacency_norm="row"`); the
paper's unnormalised A is `adjacency_norm="none"`.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from stipgraph.graphmodel.config import ModelConfig

OUTPUT_KEYS = ("future_logits", "observed_logits", "aux_logits", "edge_weights")
FEATURE_STATS = ("pedestrian", "context", "objects", "spatial", "context_spatial")
"""Inputs standardised inside the model by train-split mean/std buffers."""


def build_adjacency(edge_weights: torch.Tensor, object_mask: torch.Tensor) -> torch.Tensor:
    """Star-graph adjacency of the paper, one per frame.

    edge_weights (B, T, N+1): column 0 the context node, columns 1.. the N objects.
    object_mask (B, T, N): True for real objects. Returns A (B, T, N+2, N+2) with
    A[0, j] = A[j, 0] = w_j for j >= 1, A[j, j] = 1 for real nodes, 0 elsewhere; padded
    objects are disconnected (their row and column are zero, diagonal included).
    """
    batch, frames, n_edges = edge_weights.shape
    if object_mask.shape != (batch, frames, n_edges - 1):
        raise ValueError(f"object_mask {tuple(object_mask.shape)} does not fit edge_weights {tuple(edge_weights.shape)}")
    ones = torch.ones(batch, frames, 2, dtype=edge_weights.dtype, device=edge_weights.device)
    node_mask = torch.cat([ones, object_mask.to(edge_weights.dtype)], dim=-1)  # (B, T, N+2)
    weights = F.pad(edge_weights * node_mask[..., 1:], (1, 0))  # (B, T, N+2), entry 0 is 0
    centre = torch.zeros_like(node_mask)
    centre[..., 0] = 1.0
    star = centre.unsqueeze(-1) * weights.unsqueeze(-2)  # (B, T, N+2, N+2): row 0
    return torch.diag_embed(node_mask) + star + star.transpose(-1, -2)


def normalise_adjacency(adjacency: torch.Tensor, mode: str) -> torch.Tensor:
    """'none': A unchanged (the paper as written); 'row': D^-1 A, each real node's row sums to 1.

    Row normalisation keeps the pedestrian node's scale independent of the number of objects
    (Kipf and Welling, whom the paper follows, normalise too). Zero rows (padding) stay zero.
    """
    if mode == "none":
        return adjacency
    if mode == "row":
        return adjacency / adjacency.sum(-1, keepdim=True).clamp(min=1e-6)  # (B, T, N+2, N+2)
    raise ValueError(f"unknown adjacency normalisation {mode!r}")


class GraphIntentModel(nn.Module):
    """Embeddings -> pedestrian/context GRUs -> star-graph convolution -> aggregating GRU -> prediction GRU."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        hidden, edge = config.hidden_size, config.edge_dim
        dims = {
            "pedestrian": config.pedestrian_dim,
            "context": config.context_dim,
            "objects": config.object_dim,
            "spatial": config.spatial_dim,
            "context_spatial": config.spatial_dim,
        }
        for name in FEATURE_STATS:
            self.register_buffer(f"{name}_mean", torch.zeros(dims[name]))
            self.register_buffer(f"{name}_std", torch.ones(dims[name]))
        self.embed_pedestrian = nn.Sequential(nn.Linear(config.pedestrian_dim, hidden), nn.ReLU())
        self.embed_context = nn.Sequential(nn.Linear(config.context_dim, hidden), nn.ReLU())
        self.embed_object = nn.Sequential(nn.Linear(config.object_dim, hidden), nn.ReLU())
        self.pedestrian_gru = nn.GRU(hidden, hidden, batch_first=True)
        self.context_gru = nn.GRU(hidden, hidden, batch_first=True)
        self.edge_pedestrian = nn.Linear(hidden + config.spatial_dim, edge)  # P
        self.edge_object = nn.Linear(hidden, edge)  # Q, objects
        self.edge_context = nn.Linear(hidden, edge)  # Q, the context node
        n_weights = 1 if config.shared_graph_weights else config.graph_layers
        self.graph_weights = nn.ParameterList(
            [nn.Parameter(torch.empty(hidden, hidden)) for _ in range(n_weights if config.graph_layers else 0)]
        )
        for weight in self.graph_weights:
            nn.init.xavier_uniform_(weight)
        self.dropout = nn.Dropout(config.dropout)
        self.aggregate_gru = nn.GRU(2 * hidden, hidden, batch_first=True)
        self.observed_head = nn.Linear(hidden, 1)
        self.aux_head = nn.Linear(hidden, len(config.aux_names))
        self.prediction_gru = nn.GRU(hidden, hidden, batch_first=True)
        self.future_head = nn.Linear(hidden, 1)

    @torch.no_grad()
    def set_feature_stats(self, stats: dict[str, tuple]) -> None:
        """Store train-split mean/std per input (names in FEATURE_STATS); std < 1e-6 becomes 1."""
        for name in FEATURE_STATS:
            mean, std = stats[name]
            mean = torch.as_tensor(mean, dtype=torch.float32)
            std = torch.as_tensor(std, dtype=torch.float32)
            std = torch.where(std < 1e-6, torch.ones_like(std), std)
            getattr(self, f"{name}_mean").copy_(mean)
            getattr(self, f"{name}_std").copy_(std)

    def _standardise(self, name: str, values: torch.Tensor) -> torch.Tensor:
        return (values - getattr(self, f"{name}_mean")) / getattr(self, f"{name}_std")

    def _graph_weight(self, layer: int) -> torch.Tensor:
        return self.graph_weights[0 if self.config.shared_graph_weights else layer]

    def forward(
        self,
        pedestrian: torch.Tensor,
        context: torch.Tensor,
        objects: torch.Tensor,
        spatial: torch.Tensor,
        object_mask: torch.Tensor,
        context_spatial: torch.Tensor,
        horizon_frames: int | None = None,
    ) -> dict[str, torch.Tensor]:
        """Observed-frame features (raw, standardised here) -> logits; see OUTPUT_KEYS.

        pedestrian (B, T, Dp), context (B, T, Dc), objects (B, T, N, Do), spatial (B, T, N, 8),
        object_mask (B, T, N) bool, context_spatial (B, T, 8). `horizon_frames` (<= the
        configured K) unrolls fewer prediction steps.
        """
        horizon = self.config.horizon_frames if horizon_frames is None else horizon_frames
        if not 1 <= horizon <= self.config.horizon_frames:
            raise ValueError(f"horizon_frames must be in 1..{self.config.horizon_frames}, not {horizon}")
        mask = object_mask.bool()
        mask_f = mask.unsqueeze(-1).to(objects.dtype)  # (B, T, N, 1)
        pedestrian = self._standardise("pedestrian", pedestrian)  # (B, T, Dp)
        context = self._standardise("context", context)  # (B, T, Dc)
        objects = self._standardise("objects", objects) * mask_f  # (B, T, N, Do)
        spatial = self._standardise("spatial", spatial) * mask_f  # (B, T, N, 8)
        context_spatial = self._standardise("context_spatial", context_spatial)  # (B, T, 8)

        pedestrian_state, _ = self.pedestrian_gru(self.embed_pedestrian(pedestrian))  # (B, T, H)
        context_state, _ = self.context_gru(self.embed_context(context))  # (B, T, H)
        object_state = self.embed_object(objects) * mask_f  # (B, T, N, H)

        n_objects = objects.shape[2]
        pedestrian_tiled = pedestrian_state.unsqueeze(2).expand(-1, -1, n_objects, -1)  # (B, T, N, H)
        key_objects = F.relu(self.edge_pedestrian(torch.cat([pedestrian_tiled, spatial], dim=-1)))  # (B, T, N, E)
        value_objects = F.relu(self.edge_object(object_state))  # (B, T, N, E)
        key_context = F.relu(self.edge_pedestrian(torch.cat([pedestrian_state, context_spatial], dim=-1)))  # (B, T, E)
        value_context = F.relu(self.edge_context(context_state))  # (B, T, E)
        object_weights = torch.sigmoid((key_objects * value_objects).sum(-1)) * mask.to(objects.dtype)  # (B, T, N)
        context_weight = torch.sigmoid((key_context * value_context).sum(-1, keepdim=True))  # (B, T, 1)
        edge_weights = torch.cat([context_weight, object_weights], dim=-1)  # (B, T, N+1)

        nodes = torch.cat([pedestrian_state.unsqueeze(2), context_state.unsqueeze(2), object_state], dim=2)  # (B, T, N+2, H)
        if self.config.graph_layers:
            adjacency = normalise_adjacency(build_adjacency(edge_weights, mask), self.config.adjacency_norm)
            for layer in range(self.config.graph_layers):
                nodes = adjacency @ nodes @ self._graph_weight(layer)  # (B, T, N+2, H)
                if layer < self.config.graph_layers - 1:
                    nodes = F.relu(nodes)
        refined = torch.cat([nodes[:, :, 0], nodes[:, :, 1]], dim=-1)  # (B, T, 2H)

        aggregated, last = self.aggregate_gru(self.dropout(refined))  # (B, T, H), (1, B, H)
        observed_logits = self.observed_head(aggregated).squeeze(-1)  # (B, T)
        aux_logits = self.aux_head(aggregated)  # (B, T, n_aux)
        seed = last.transpose(0, 1).expand(-1, horizon, -1)  # (B, K, H)
        future, _ = self.prediction_gru(seed.contiguous(), last)  # (B, K, H)
        future_logits = self.future_head(self.dropout(future)).squeeze(-1)  # (B, K)
        return {
            "future_logits": future_logits,
            "observed_logits": observed_logits,
            "aux_logits": aux_logits,
            "edge_weights": edge_weights,
        }
