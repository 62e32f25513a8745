"""The pedestrian-centric spatiotemporal graph model (the paper's concat baseline in the same class):
window input tensors -> crossing logits.

Node order in every per-frame graph: 0 the pedestrian, 1 the context node, 2.. the N (padded)
objects. See Liu et al. section III. One deviation is a default that
config can undo: the adjacency is row-normalised (`adjacency_norm="row"`); the paper's
unnormalised A is `adjacency_norm="none"`. Every ablation of the paper is a `ModelConfig` switch
of the one `GraphIntentModel`. Every crossing network (`models.sequence` too) shares one forward
contract: the INPUT_KEYS tensors of a batch in, a dict with `future_logits` (B, K),
`observed_logits` (B, T) and `aux_logits` (B, T, n_aux) out (CONTRACT_KEYS).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn
from torch.nn import functional as F

from stipgraph.graphmodel.settings.model import ModelConfig
from stipgraph.graphmodel.models.layers import (
    SWITCH_BIAS,
    StandardisedModel,
    boxes_from_spatial,
    build_adjacency,
    build_full_adjacency,
    check_horizon,
    masked_pool,
    normalise_adjacency,
    pairwise_spatial,
    switching_logits,
)
from stipgraph.graphmodel.models.motion import BOX_MOTION_DIM, EGO_MOTION_DIM, box_motion, ego_motion
from stipgraph.graphmodel.models.summary import SUMMARY_DIM, window_summary

OUTPUT_KEYS = ("future_logits", "observed_logits", "aux_logits", "edge_weights")
"""What the graph model returns; `edge_weights` (B, T, N+1) only when it has a graph with objects."""
CONTRACT_KEYS = ("future_logits", "observed_logits", "aux_logits")
"""What every crossing network returns (`models.graph`, `models.sequence`)."""
UNION_EXTRA = 17
"""Concat's union node beyond the 2H pooled object states: masked mean and max of the 8-d
spatial vectors, and the fraction of object slots filled."""


class ObjectNodes(NamedTuple):
    """A window's object nodes: states (B, T, N, H), zero where padded or dropped; which are real, (B, T, N)
    bool and (B, T, N, 1) float; standardised spatial vectors (B, T, N, 8), zero where not real."""

    state: torch.Tensor
    mask: torch.Tensor
    mask_f: torch.Tensor
    std_spatial: torch.Tensor


def _shift_mlp(inputs: int, hidden: int, shifts: int) -> nn.Sequential:
    """Linear, ReLU, Linear to `shifts` logit shifts, its output layer zero: no shift until trained."""
    mlp = nn.Sequential(nn.Linear(inputs, hidden), nn.ReLU(), nn.Linear(hidden, shifts))
    nn.init.zeros_(mlp[2].weight)
    nn.init.zeros_(mlp[2].bias)
    return mlp


class GraphIntentModel(StandardisedModel):
    """Embeddings -> pedestrian/context GRUs -> graph convolution -> aggregating GRU -> prediction GRU.

    `config.model == "concat"` is the paper's concat baseline in the same class: no graph; the
    context node's input adds an embedding of the union of all objects (masked mean and max of
    the object embeddings and spatial vectors), then the same GRUs. Its parameters carry the
    graph model's names, so `initialise_from` can start a graph model from a concat run.
    """

    def __init__(self, config: ModelConfig):
        super().__init__(config)
        hidden, edge = config.hidden_size, config.edge_dim
        self.has_graph = config.model == "graph"
        self.uses_context = config.features != "pedestrian_only"  # a context node
        self.has_edges = self.has_graph and self.uses_context and config.graph_layers > 0
        self.uses_objects = self.uses_context and (self.has_edges or config.model == "concat" or config.context_gru)
        motion = (BOX_MOTION_DIM if config.box_motion else 0) + (EGO_MOTION_DIM if config.ego_motion else 0)
        own = config.appearance_width if config.pedestrian_inputs == "appearance" else config.pedestrian_dim
        self.embed_pedestrian = nn.Sequential(nn.Linear(own + motion, hidden), nn.ReLU())
        if self.uses_context:
            self.embed_context = nn.Sequential(nn.Linear(config.context_dim, hidden), nn.ReLU())
        if self.uses_objects:
            self.embed_object = nn.Sequential(nn.Linear(config.object_dim, hidden), nn.ReLU())
        if config.temporal and config.pedestrian_gru:
            self.pedestrian_gru = nn.GRU(hidden, hidden, batch_first=True)
        if self.uses_context and config.temporal:
            self.context_gru = nn.GRU(hidden, hidden, batch_first=True)
        if self.has_edges:
            self.edge_pedestrian = nn.Linear(hidden + config.spatial_dim, edge)  # P
            self.edge_object = nn.Linear(hidden, edge)  # Q, objects
            self.edge_context = nn.Linear(hidden, edge)  # Q, the context node
        layers = config.graph_layers if self.has_graph else 0
        n_weights = (1 if config.shared_graph_weights else layers) if layers else 0
        self.graph_weights = nn.ParameterList([nn.Parameter(torch.empty(hidden, hidden)) for _ in range(n_weights)])
        for weight in self.graph_weights:
            nn.init.xavier_uniform_(weight)
        self.dropout = nn.Dropout(config.dropout)
        width = hidden * (1 + int(self.uses_context) + int(config.context_gru) + int(config.pedestrian_skip))
        if config.temporal:
            self.aggregate_gru = nn.GRU(width, hidden, batch_first=True)
        else:
            self.aggregate_mlp = nn.Sequential(nn.Linear(width, hidden), nn.ReLU())
        self.observed_head = nn.Linear(hidden, 1)
        self.aux_head = nn.Linear(hidden, len(config.aux_names))
        if config.temporal:
            self.prediction_gru = nn.GRU(hidden, hidden, batch_first=True)
            self.future_head = nn.Linear(hidden, 2 if config.future_head == "switching" else 1)
            if config.future_head == "switching":
                nn.init.constant_(self.future_head.bias, SWITCH_BIAS)
        else:
            self.future_direct_head = nn.Linear(hidden, config.horizon_frames)
        if self.uses_objects and config.features == "with_object_class":
            self.embed_class = nn.Embedding(config.n_object_classes, hidden)
        if config.model == "concat":
            self.embed_union = nn.Sequential(nn.Linear(2 * hidden + UNION_EXTRA, hidden), nn.ReLU())
        if config.context_gru:
            self.extra_context_gru = nn.GRU(hidden, hidden, batch_first=True)
        self.wide = None
        if config.wide:
            shifts = 3 if config.future_head == "switching" else 1  # now, start and stop, or the one future logit
            self.wide = _shift_mlp(SUMMARY_DIM, config.wide_hidden, shifts)
            self.register_buffer("summary_mean", torch.zeros(SUMMARY_DIM))
            self.register_buffer("summary_std", torch.ones(SUMMARY_DIM))
        self.wide_start = None
        if config.wide_start:  # the start logit's own MLP of the summary and the last frame's scene
            self.wide_start = _shift_mlp(SUMMARY_DIM + config.context_dim, config.wide_hidden, 1)

    def set_summary_stats(self, mean, std) -> None:
        """Store the train windows' mean/std of `window_summary` (the wide path's standardisation); std < 1e-6 -> 1."""
        self._store_stats("summary", mean, std)

    def wide_shift(self, summary: torch.Tensor, context: torch.Tensor | None = None
                   ) -> tuple[torch.Tensor | None, torch.Tensor]:
        """The wide path: `window_summary` rows (B, SUMMARY_DIM) -> the shift (B, 1) of the switching head's now logit
        and the shifts (B, 1, 2) of its start and stop logits at every future step, or (None, the shift (B, 1) of
        every future logit) for the paper's head. With `wide_start`, its MLP reads the summary beside `context`,
        the raw context (B, Dc) of the window's last frame, standardised, for one more shift of the start logit."""
        reading = self._standardise("summary", summary)
        shift = self.wide(reading)
        if self.config.future_head != "switching":
            return None, shift
        per_step = shift[:, None, 1:]  # (B, 1, 2)
        if self.wide_start is not None:
            start = self.wide_start(torch.cat([reading, self._standardise("context", context)], dim=-1))  # (B, 1)
            per_step = per_step + torch.cat([start, torch.zeros_like(start)], dim=-1).unsqueeze(1)
        return shift[:, :1], per_step

    def _observed_logits(self, aggregated: torch.Tensor, context_spatial: torch.Tensor) -> torch.Tensor:
        """Each observed frame's crossing logit (B, T); with `wide_observed`, plus the wide path's now shift of the
        window up to that frame (its earlier rows repeating its first, `window_summary`'s convention), which at
        the last frame is the now logit's own shift."""
        observed = self.observed_head(aggregated).squeeze(-1)
        if not self.config.wide_observed:
            return observed
        batch, frames = context_spatial.shape[:2]
        steps = torch.arange(frames, device=context_spatial.device)
        index = (steps.view(-1, 1) - frames + 1 + steps.view(1, -1)).clamp(min=0)  # (T, T): row j of frame t's window
        windows = context_spatial[:, index].reshape(batch * frames, frames, -1)  # (B * T, T, 8)
        summary = window_summary(windows, (steps + 1).repeat(batch))
        return observed + self.wide(self._standardise("summary", summary))[:, 0].view(batch, frames)

    def _noisy(self, values: torch.Tensor) -> torch.Tensor:
        """Standardised inputs plus N(0, input_noise^2) while training (a regulariser); unchanged in eval."""
        if not self.training or self.config.input_noise <= 0:
            return values
        return values + self.config.input_noise * torch.randn_like(values)

    def _graph_weight(self, layer: int) -> torch.Tensor:
        return self.graph_weights[0 if self.config.shared_graph_weights else layer]

    def _edge_function(self, keys: torch.Tensor, spatial: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
        """sigmoid(ReLU(P[key, s]) . ReLU(values)): keys (..., H), spatial (..., 8), values (..., E) -> (...)."""
        return torch.sigmoid((F.relu(self.edge_pedestrian(torch.cat([keys, spatial], dim=-1))) * values).sum(-1))

    def _pair_weights(self, context_state: torch.Tensor, object_state: torch.Tensor, raw_spatial: torch.Tensor,
                      raw_context_spatial: torch.Tensor) -> torch.Tensor:
        """Weights (B, T, N+1, N+1) of every pair of non-pedestrian nodes for the fully connected graph."""
        others = torch.cat([context_state.unsqueeze(2), object_state], dim=2)  # (B, T, N+1, H)
        if self.config.fully_connected_edges == "uniform":
            return others.new_ones(*others.shape[:3], others.shape[2])
        pair_spatial = pairwise_spatial(boxes_from_spatial(raw_spatial, raw_context_spatial))  # (B, T, N+1, N+1, 8)
        pair_spatial = self._standardise("spatial", pair_spatial)
        values = torch.cat([F.relu(self.edge_context(context_state)).unsqueeze(2),
                            F.relu(self.edge_object(object_state))], dim=2)  # (B, T, N+1, E)
        n_nodes = others.shape[2]
        keys = others.unsqueeze(3).expand(-1, -1, -1, n_nodes, -1)  # (B, T, N+1, N+1, H): row i
        weights = self._edge_function(keys, pair_spatial, values.unsqueeze(2))  # (B, T, N+1, N+1)
        return (weights + weights.transpose(-1, -2)) / 2

    def _temporal(self, name: str, values: torch.Tensor) -> torch.Tensor:
        module = getattr(self, name, None)
        return values if module is None else module(values)[0]

    def forward(
        self,
        pedestrian: torch.Tensor,
        context: torch.Tensor,
        objects: torch.Tensor,
        spatial: torch.Tensor,
        object_mask: torch.Tensor,
        context_spatial: torch.Tensor,
        object_class: torch.Tensor | None = None,
        horizon_frames: int | None = None,
    ) -> dict[str, torch.Tensor]:
        """Observed-frame features (raw, standardised here) -> logits; see OUTPUT_KEYS.

        pedestrian (B, T, Dp), context (B, T, Dc), objects (B, T, N, Do), spatial (B, T, N, 8),
        object_mask (B, T, N) bool, context_spatial (B, T, 8), object_class (B, T, N) int
        (needed by features with_object_class only). `horizon_frames` (<= the configured K)
        produces fewer future steps (a prefix). The parts are those of `OnlineGraphStep`: the
        pedestrian's state, the object and context nodes, the graph, the aggregating GRU and the heads.
        """
        horizon = check_horizon(self.config, horizon_frames)
        pedestrian_state = self._pedestrian_state(pedestrian, context_spatial)  # (B, T, H)
        context_input = None
        if self.uses_context:
            context_input = self.embed_context(self._noisy(self._standardise("context", context)))  # (B, T, H)
        alone = self._alone(pedestrian.shape[0], pedestrian.device)
        found = None
        if self.uses_objects:
            found = self._object_nodes(objects, spatial, object_mask, object_class, alone)
            if self.config.model == "concat":
                context_input = context_input + self._union(found)  # (B, T, H)
        context_state = self._context_state(context_input, alone) if self.uses_context else None
        parts, out = self._graph(pedestrian_state, context_state, found, spatial, context_spatial, alone)
        refined = self.dropout(torch.cat(parts, dim=-1))  # (B, T, width)
        heads = self._heads(refined, context, context_spatial, horizon)
        return {**{key: heads.pop(key) for key in CONTRACT_KEYS}, **out, **heads}

    def _pedestrian_state(self, pedestrian: torch.Tensor, context_spatial: torch.Tensor) -> torch.Tensor:
        """The pedestrian node's state (B, T, H): standardised features (noisy while training), box and ego
        motion beside them where switched on, embedded, through the pedestrian GRU."""
        pedestrian = self._noisy(self.pedestrian_columns(self._standardise("pedestrian", pedestrian)))  # (B, T, D)
        if self.config.box_motion:
            pedestrian = torch.cat([pedestrian, box_motion(context_spatial)], dim=-1)
        if self.config.ego_motion:
            pedestrian = torch.cat([pedestrian, ego_motion(context_spatial)], dim=-1)
        return self._temporal("pedestrian_gru", self.embed_pedestrian(pedestrian))

    def pedestrian_columns(self, standardised: torch.Tensor) -> torch.Tensor:
        """The standardised pedestrian columns (..., Dp) the node reads: all, or the appearance columns alone."""
        if self.config.pedestrian_inputs == "appearance":
            return standardised[..., standardised.shape[-1] - self.config.appearance_width:]
        return standardised

    def _alone(self, batch: int, device: torch.device) -> torch.Tensor | None:
        """Training only: the windows (B,) whose whole neighbourhood, context node and objects, is dropped."""
        if self.training and self.config.neighbour_dropout > 0 and self.uses_context:
            return torch.rand(batch, device=device) < self.config.neighbour_dropout
        return None

    def _object_nodes(self, objects: torch.Tensor, spatial: torch.Tensor, object_mask: torch.Tensor,
                      object_class: torch.Tensor | None, alone: torch.Tensor | None) -> ObjectNodes:
        """The object nodes of every frame: their states, which are real (node dropout applied while training)
        and their standardised spatial vectors."""
        config = self.config
        mask = object_mask.bool()
        if alone is not None:
            mask = mask & ~alone[:, None, None]
        if self.training and config.node_dropout > 0:  # drop whole object nodes of whole windows
            keep = torch.rand(mask.shape[0], 1, mask.shape[2], device=mask.device) >= config.node_dropout
            mask = mask & keep  # (B, T, N)
        mask_f = mask.unsqueeze(-1).to(objects.dtype)  # (B, T, N, 1)
        std_spatial = self._standardise("spatial", spatial) * mask_f  # (B, T, N, 8)
        state = self.embed_object(self._noisy(self._standardise("objects", objects)))  # (B, T, N, H)
        if config.features == "with_object_class":
            if object_class is None:
                raise ValueError("features with_object_class needs the object_class input")
            state = state + self.embed_class(object_class.long().clamp(0, config.n_object_classes - 1))
        return ObjectNodes(state * mask_f, mask, mask_f, std_spatial)

    def _union(self, found: ObjectNodes) -> torch.Tensor:
        """Concat's union node (B, T, H): pooled object states and spatial vectors, embedded."""
        mean_state, max_state = masked_pool(found.state, found.mask_f)  # (B, T, H) each
        mean_spatial, max_spatial = masked_pool(found.std_spatial, found.mask_f)  # (B, T, 8) each
        return self.embed_union(torch.cat([mean_state, max_state, mean_spatial, max_spatial, found.mask_f.mean(2)],
                                          dim=-1))

    def _context_state(self, context_input: torch.Tensor, alone: torch.Tensor | None) -> torch.Tensor:
        """The context node's state (B, T, H), zero in the windows whose neighbourhood is dropped."""
        context_state = self._temporal("context_gru", context_input)
        if alone is not None:
            context_state = context_state * (~alone).to(context_state.dtype)[:, None, None]
        return context_state

    def _graph(self, pedestrian_state: torch.Tensor, context_state: torch.Tensor | None, found: ObjectNodes | None,
               spatial: torch.Tensor, context_spatial: torch.Tensor,
               alone: torch.Tensor | None) -> tuple[list[torch.Tensor], dict[str, torch.Tensor]]:
        """Graph convolution over each frame's graph -> the rows the aggregating GRU reads (the refined
        pedestrian and context rows, the pooled objects with the extra context GRU, the pedestrian's own state
        with the skip), and `edge_weights` where the graph has edges."""
        config = self.config
        nodes = [pedestrian_state.unsqueeze(2)]  # node rows of X: (B, T, 1, H) each, objects (B, T, N, H)
        if context_state is not None:
            nodes.append(context_state.unsqueeze(2))
        if found is not None:
            nodes.append(found.state)
        nodes = torch.cat(nodes, dim=2)  # (B, T, M, H), M = 1, 2 or N+2
        out: dict[str, torch.Tensor] = {}
        adjacency = None
        if self.has_edges:
            adjacency, out["edge_weights"] = self._adjacency(pedestrian_state, context_state, found, spatial,
                                                             context_spatial, alone)
        if self.has_graph:
            for layer in range(config.graph_layers):
                nodes = nodes if adjacency is None else adjacency @ nodes  # a lone pedestrian: A = [1]
                nodes = nodes @ self._graph_weight(layer)  # (B, T, M, H)
                if layer < config.graph_layers - 1:
                    nodes = F.relu(nodes)
        parts = [nodes[:, :, 0]]
        if self.uses_context:
            parts.append(nodes[:, :, 1])
        if config.context_gru:
            refined_objects, _ = masked_pool(nodes[:, :, 2:], found.mask_f)  # (B, T, H)
            parts.append(self.extra_context_gru(refined_objects)[0])
        if config.pedestrian_skip:  # the pedestrian's own state, undiluted by its neighbours
            parts.append(pedestrian_state)
        return parts, out

    def _adjacency(self, pedestrian_state: torch.Tensor, context_state: torch.Tensor, found: ObjectNodes,
                   spatial: torch.Tensor, context_spatial: torch.Tensor,
                   alone: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """The normalised adjacency (B, T, N+2, N+2) from the edge function, and the pedestrian's edge weights
        (B, T, N+1) to the context node and each object."""
        config = self.config
        values = F.relu(self.edge_object(found.state))  # (B, T, N, E)
        keys = pedestrian_state.unsqueeze(2).expand(-1, -1, found.state.shape[2], -1)  # (B, T, N, H)
        object_weights = self._edge_function(keys, found.std_spatial, values) * found.mask.to(found.mask_f.dtype)
        context_weight = self._edge_function(pedestrian_state, self._standardise(
            "context_spatial", context_spatial), F.relu(self.edge_context(context_state)))  # (B, T)
        if alone is not None:
            context_weight = context_weight * (~alone).to(context_weight.dtype)[:, None]
        edge_weights = torch.cat([context_weight.unsqueeze(-1), object_weights], dim=-1)  # (B, T, N+1)
        if config.graph_type == "fully_connected":
            pairs = self._pair_weights(context_state, found.state, spatial * found.mask_f, context_spatial)
            adjacency = build_full_adjacency(edge_weights, pairs, found.mask)
        else:
            adjacency = build_adjacency(edge_weights, found.mask)
        return normalise_adjacency(adjacency, config.adjacency_norm), edge_weights

    def _heads(self, refined: torch.Tensor, context: torch.Tensor, context_spatial: torch.Tensor,
               horizon: int) -> dict[str, torch.Tensor]:
        """The aggregating GRU (or MLP) over the refined rows, then the future, observed and auxiliary heads."""
        config = self.config
        out: dict[str, torch.Tensor] = {}
        if config.temporal:
            aggregated, last = self.aggregate_gru(refined)  # (B, T, H), (1, B, H)
            seed = last.transpose(0, 1).expand(-1, horizon, -1)  # (B, K, H)
            future, _ = self.prediction_gru(seed.contiguous(), last)  # (B, K, H)
            shift = None if self.wide is None else self.wide_shift(window_summary(context_spatial), context[:, -1])
            if config.future_head == "switching":
                now = self.observed_head(aggregated[:, -1])  # (B, 1): crossing at the last observed frame
                hazards = self.future_head(self.dropout(future))  # (B, K, 2)
                if shift is not None:
                    now, hazards = now + shift[0], hazards + shift[1]
                out["now_logits"], out["hazard_logits"] = now, hazards
                future_logits = switching_logits(now, hazards)  # (B, K)
            else:
                future_logits = self.future_head(self.dropout(future)).squeeze(-1)  # (B, K)
                if shift is not None:
                    future_logits = future_logits + shift[1]
        else:
            aggregated = self.aggregate_mlp(refined)  # (B, T, H)
            pooled = aggregated.mean(1) if config.temporal_pool == "mean" else aggregated[:, -1]  # (B, H)
            future_logits = self.future_direct_head(self.dropout(pooled))[:, :horizon]  # (B, K)
        return {
            "future_logits": future_logits,
            "observed_logits": self._observed_logits(aggregated, context_spatial),  # (B, T)
            "aux_logits": self.aux_head(aggregated),  # (B, T, n_aux)
            **out,
        }
