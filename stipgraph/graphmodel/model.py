"""The pedestrian-centric spatiotemporal graph model and its neural baselines: window input tensors -> crossing logits.

Node order in every per-frame graph: 0 the pedestrian, 1 the context node, 2.. the N (padded)
objects. See DESIGN.md "The model" and Liu et al. section III. One deviation is a default that
config can undo: the adjacency is row-normalised (`adjacency_norm="row"`); the paper's
unnormalised A is `adjacency_norm="none"`. Every ablation of the paper is a `ModelConfig` switch
of the one `GraphIntentModel` (the concat baseline included); `BoxGRUModel` and
`TemporalCNNModel` are the gru_boxes and cnn1d baselines. All share one forward contract:
the INPUT_KEYS tensors of a batch in, a dict with `future_logits` (B, K), `observed_logits`
(B, T) and `aux_logits` (B, T, n_aux) out; `build_model` makes any of them from its config.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn
from torch.nn import functional as F

from stipgraph.graphmodel.config import ModelConfig

OUTPUT_KEYS = ("future_logits", "observed_logits", "aux_logits", "edge_weights")
"""What the graph model returns; `edge_weights` (B, T, N+1) only when it has a graph with objects."""
CONTRACT_KEYS = ("future_logits", "observed_logits", "aux_logits")
"""What every model of `build_model` returns."""
FEATURE_STATS = ("pedestrian", "context", "objects", "spatial", "context_spatial")
"""Inputs standardised inside the model by train-split mean/std buffers."""
SWITCH_BIAS = -4.0
"""Initial hazard logit of the switching head: about 2% of starting or stopping per frame."""
SWITCH_EPSILON = 1e-5
"""Switching probabilities are clipped to [eps, 1 - eps] before they become logits."""
BOX_MOTION_LAGS = (1, 5, 15)
"""Frame lags of `box_motion`'s backward differences."""
BOX_MOTION_FPS = 30.0
"""Frames per second `box_motion` assumes when it turns per-frame changes into per-second ones."""
UNION_EXTRA = 17
"""Concat's union node beyond the 2H pooled object states: masked mean and max of the 8-d
spatial vectors, and the fraction of object slots filled."""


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


def build_full_adjacency(edge_weights: torch.Tensor, pair_weights: torch.Tensor, object_mask: torch.Tensor) -> torch.Tensor:
    """Fully connected adjacency: the star of `build_adjacency` plus every pair of non-pedestrian nodes.

    pair_weights (B, T, N+1, N+1) over the context node and the N objects (symmetric; its
    diagonal is ignored). Padded objects stay disconnected.
    """
    star = build_adjacency(edge_weights, object_mask)  # (B, T, N+2, N+2)
    ones = torch.ones(*object_mask.shape[:2], 1, dtype=star.dtype, device=star.device)
    real = torch.cat([ones, object_mask.to(star.dtype)], dim=-1)  # (B, T, N+1)
    n_nodes = real.shape[-1]
    off_diagonal = 1.0 - torch.eye(n_nodes, dtype=star.dtype, device=star.device)
    pairs = pair_weights * real.unsqueeze(-1) * real.unsqueeze(-2) * off_diagonal  # (B, T, N+1, N+1)
    return star + F.pad(pairs, (1, 0, 1, 0))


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


def boxes_from_spatial(spatial: torch.Tensor, context_spatial: torch.Tensor) -> torch.Tensor:
    """Image-normalised boxes (B, T, N+1, 4) of the context node (the whole image) and the N objects.

    Raw (unstandardised) inputs: the pedestrian's box is the image minus `context_spatial`'s
    corner offsets, an object's is the pedestrian's plus its `spatial` corner offsets.
    """
    image = torch.tensor([0.0, 0.0, 1.0, 1.0], dtype=spatial.dtype, device=spatial.device)
    pedestrian = image - context_spatial[..., :4]  # (B, T, 4)
    objects = pedestrian.unsqueeze(2) + spatial[..., :4]  # (B, T, N, 4)
    whole = image.expand(*pedestrian.shape[:2], 1, 4)  # (B, T, 1, 4)
    return torch.cat([whole, objects], dim=2)


def pairwise_spatial(boxes: torch.Tensor) -> torch.Tensor:
    """The 8-d spatial vector of box j against box i for every pair: (B, T, M, 4) -> (B, T, M, M, 8)."""
    first = boxes.unsqueeze(-2)  # (B, T, M, 1, 4): i
    second = boxes.unsqueeze(-3)  # (B, T, 1, M, 4): j
    corners = second - first  # (B, T, M, M, 4)
    centre = (corners[..., :2] + corners[..., 2:]) / 2
    union = torch.maximum(first[..., 2:], second[..., 2:]) - torch.minimum(first[..., :2], second[..., :2])
    return torch.cat([corners, centre, union.expand_as(centre)], dim=-1)


def masked_pool(values: torch.Tensor, mask_f: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Masked mean and max over the object axis: (B, T, N, D), (B, T, N, 1) -> two (B, T, D); 0 without objects."""
    count = mask_f.sum(2)  # (B, T, 1)
    mean = (values * mask_f).sum(2) / count.clamp(min=1.0)
    lowest = torch.finfo(values.dtype).min
    peak = values.masked_fill(mask_f == 0, lowest).amax(2)
    return mean, torch.where(count > 0, peak, torch.zeros_like(peak))


def _log_survival(hazard_logits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Log probabilities (B, K) of no start yet and of no stop yet by each future step, from the
    per-step start and stop hazard logits (B, K, 2)."""
    return (torch.cumsum(-F.softplus(hazard_logits[..., 0]), dim=1),
            torch.cumsum(-F.softplus(hazard_logits[..., 1]), dim=1))


def switching_logits(now_logit: torch.Tensor, hazard_logits: torch.Tensor) -> torch.Tensor:
    """Future crossing logits (B, K) of a two-state process: crossing now, then per-step hazards.

    now_logit (B, 1): crossing at the last observed frame; hazard_logits (B, K, 2): per future
    step, the logits of starting to cross (if not crossing) and of stopping (if crossing).
    p_k = s * prod_{j<=k} (1 - stop_j) + (1 - s) * (1 - prod_{j<=k} (1 - start_j)).
    """
    log_out, log_in = _log_survival(hazard_logits)
    keep_out, keep_in = log_out.exp(), log_in.exp()  # (B, K): no start yet, no stop yet
    crossing = torch.sigmoid(now_logit)  # (B, 1)
    prob = crossing * keep_in + (1.0 - crossing) * (1.0 - keep_out)  # (B, K)
    prob = prob.clamp(SWITCH_EPSILON, 1.0 - SWITCH_EPSILON)
    return torch.log(prob) - torch.log1p(-prob)


def switching_branch_logits(hazard_logits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Logits (B, K) of the two branches of `switching_logits`: crossing by step k having started
    out not crossing (1 - prod (1 - start_j)), and still crossing having started out crossing."""
    log_out, log_in = _log_survival(hazard_logits)  # (B, K) each
    started = (-torch.expm1(log_out)).clamp(SWITCH_EPSILON, 1.0 - SWITCH_EPSILON)
    stayed = log_in.exp().clamp(SWITCH_EPSILON, 1.0 - SWITCH_EPSILON)
    return torch.log(started) - torch.log1p(-started), torch.log(stayed) - torch.log1p(-stayed)


def box_motion(context_spatial: torch.Tensor, lags: tuple[int, ...] = BOX_MOTION_LAGS) -> torch.Tensor:
    """Motion of the pedestrian's box against the image centre line, (B, T, 8) -> (B, T, 4 + 4 * len(lags)).

    From the raw `context_spatial` (so in any feature mode): the box's centre offset from the
    image centre (x, y), log width and log height, then per lag L the per-second change (at
    30 frames per second) over the last L frames of the x offset, of the log height, of the
    distance |x offset| (negative: approaching the centre line, where the car drives) and of
    the y offset. Frames before the window's first repeat it (zero motion).
    """
    image = torch.tensor([0.0, 0.0, 1.0, 1.0], dtype=context_spatial.dtype, device=context_spatial.device)
    box = image - context_spatial[..., :4]  # (B, T, 4)
    offset = (box[..., :2] + box[..., 2:]) / 2 - 0.5  # (B, T, 2)
    size = (box[..., 2:] - box[..., :2]).clamp(min=1e-3).log()  # (B, T, 2)
    tracked = torch.stack([offset[..., 0], size[..., 1], offset[..., 0].abs(), offset[..., 1]], dim=-1)  # (B, T, 4)
    columns = [offset, size]
    for lag in lags:
        earlier = torch.cat([tracked[:, :1].expand(-1, min(lag, tracked.shape[1]), -1), tracked[:, :-lag]], dim=1)
        columns.append((tracked - earlier[:, : tracked.shape[1]]) * (BOX_MOTION_FPS / lag))
    return torch.cat(columns, dim=-1)


def check_horizon(config: ModelConfig, horizon_frames: int | None) -> int:
    """The number of future steps to produce: the configured K, or a prefix of it."""
    horizon = config.horizon_frames if horizon_frames is None else horizon_frames
    if not 1 <= horizon <= config.horizon_frames:
        raise ValueError(f"horizon_frames must be in 1..{config.horizon_frames}, not {horizon}")
    return horizon


class StandardisedModel(nn.Module):
    """Train-split mean/std buffers of every input in FEATURE_STATS (shared by all neural models)."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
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
        motion = 4 + 4 * len(BOX_MOTION_LAGS) if config.box_motion else 0
        self.embed_pedestrian = nn.Sequential(nn.Linear(config.pedestrian_dim + motion, hidden), nn.ReLU())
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
        width = hidden * (1 + int(self.uses_context) + int(config.context_gru))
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
        produces fewer future steps (a prefix).
        """
        config = self.config
        horizon = check_horizon(config, horizon_frames)
        pedestrian = self._noisy(self._standardise("pedestrian", pedestrian))  # (B, T, Dp)
        if config.box_motion:
            pedestrian = torch.cat([pedestrian, box_motion(context_spatial)], dim=-1)
        pedestrian_state = self._temporal("pedestrian_gru", self.embed_pedestrian(pedestrian))  # (B, T, H)
        out: dict[str, torch.Tensor] = {}
        nodes = [pedestrian_state.unsqueeze(2)]  # node rows of X: (B, T, 1, H) each, objects (B, T, N, H)
        adjacency = None
        if self.uses_context:
            context_input = self.embed_context(self._noisy(self._standardise("context", context)))  # (B, T, H)
        if self.uses_objects:
            mask = object_mask.bool()
            if self.training and config.node_dropout > 0:  # drop whole object nodes of whole windows
                keep = torch.rand(mask.shape[0], 1, mask.shape[2], device=mask.device) >= config.node_dropout
                mask = mask & keep  # (B, T, N)
            mask_f = mask.unsqueeze(-1).to(objects.dtype)  # (B, T, N, 1)
            std_spatial = self._standardise("spatial", spatial) * mask_f  # (B, T, N, 8)
            object_state = self.embed_object(self._noisy(self._standardise("objects", objects)))  # (B, T, N, H)
            if config.features == "with_object_class":
                if object_class is None:
                    raise ValueError("features with_object_class needs the object_class input")
                object_state = object_state + self.embed_class(object_class.long().clamp(0, config.n_object_classes - 1))
            object_state = object_state * mask_f
            if config.model == "concat":
                mean_state, max_state = masked_pool(object_state, mask_f)  # (B, T, H) each
                mean_spatial, max_spatial = masked_pool(std_spatial, mask_f)  # (B, T, 8) each
                union = torch.cat([mean_state, max_state, mean_spatial, max_spatial, mask_f.mean(2)], dim=-1)
                context_input = context_input + self.embed_union(union)  # (B, T, H)
        if self.uses_context:
            context_state = self._temporal("context_gru", context_input)  # (B, T, H)
            nodes.append(context_state.unsqueeze(2))
        if self.uses_objects:
            nodes.append(object_state)
        nodes = torch.cat(nodes, dim=2)  # (B, T, M, H), M = 1, 2 or N+2
        if self.has_edges:
            values = F.relu(self.edge_object(object_state))  # (B, T, N, E)
            keys = pedestrian_state.unsqueeze(2).expand(-1, -1, objects.shape[2], -1)  # (B, T, N, H)
            object_weights = self._edge_function(keys, std_spatial, values) * mask.to(objects.dtype)  # (B, T, N)
            context_weight = self._edge_function(pedestrian_state, self._standardise(
                "context_spatial", context_spatial), F.relu(self.edge_context(context_state)))  # (B, T)
            edge_weights = torch.cat([context_weight.unsqueeze(-1), object_weights], dim=-1)  # (B, T, N+1)
            out["edge_weights"] = edge_weights
            if config.graph_type == "fully_connected":
                pairs = self._pair_weights(context_state, object_state, spatial * mask_f, context_spatial)
                adjacency = build_full_adjacency(edge_weights, pairs, mask)
            else:
                adjacency = build_adjacency(edge_weights, mask)
            adjacency = normalise_adjacency(adjacency, config.adjacency_norm)  # (B, T, N+2, N+2)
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
            refined_objects, _ = masked_pool(nodes[:, :, 2:], mask_f)  # (B, T, H)
            parts.append(self.extra_context_gru(refined_objects)[0])
        refined = self.dropout(torch.cat(parts, dim=-1))  # (B, T, width)

        if config.temporal:
            aggregated, last = self.aggregate_gru(refined)  # (B, T, H), (1, B, H)
            seed = last.transpose(0, 1).expand(-1, horizon, -1)  # (B, K, H)
            future, _ = self.prediction_gru(seed.contiguous(), last)  # (B, K, H)
            if config.future_head == "switching":
                now = self.observed_head(aggregated[:, -1])  # (B, 1): crossing at the last observed frame
                hazards = self.future_head(self.dropout(future))  # (B, K, 2)
                out["now_logits"], out["hazard_logits"] = now, hazards
                future_logits = switching_logits(now, hazards)  # (B, K)
            else:
                future_logits = self.future_head(self.dropout(future)).squeeze(-1)  # (B, K)
        else:
            aggregated = self.aggregate_mlp(refined)  # (B, T, H)
            pooled = aggregated.mean(1) if config.temporal_pool == "mean" else aggregated[:, -1]  # (B, H)
            future_logits = self.future_direct_head(self.dropout(pooled))[:, :horizon]  # (B, K)
        result = {
            "future_logits": future_logits,
            "observed_logits": self.observed_head(aggregated).squeeze(-1),  # (B, T)
            "aux_logits": self.aux_head(aggregated),  # (B, T, n_aux)
        }
        result.update(out)
        return result


class BoxGRUModel(StandardisedModel):
    """gru_boxes: one GRU over the embedded pedestrian box/motion features, a prediction GRU over the future.

    Reads `pedestrian` only; every other input is accepted and ignored.
    """

    def __init__(self, config: ModelConfig):
        super().__init__(config)
        hidden = config.hidden_size
        self.embed_pedestrian = nn.Sequential(nn.Linear(config.pedestrian_dim, hidden), nn.ReLU())
        self.pedestrian_gru = nn.GRU(hidden, hidden, batch_first=True)
        self.dropout = nn.Dropout(config.dropout)
        self.prediction_gru = nn.GRU(hidden, hidden, batch_first=True)
        self.future_head = nn.Linear(hidden, 1)
        self.observed_head = nn.Linear(hidden, 1)
        self.aux_head = nn.Linear(hidden, len(config.aux_names))

    def forward(self, pedestrian: torch.Tensor, context: torch.Tensor | None = None, objects: torch.Tensor | None = None,
                spatial: torch.Tensor | None = None, object_mask: torch.Tensor | None = None,
                context_spatial: torch.Tensor | None = None, object_class: torch.Tensor | None = None,
                horizon_frames: int | None = None) -> dict[str, torch.Tensor]:
        """pedestrian (B, T, Dp) -> CONTRACT_KEYS logits."""
        horizon = check_horizon(self.config, horizon_frames)
        states, last = self.pedestrian_gru(self.embed_pedestrian(self._standardise("pedestrian", pedestrian)))
        states = self.dropout(states)  # (B, T, H)
        seed = last.transpose(0, 1).expand(-1, horizon, -1).contiguous()  # (B, K, H)
        future, _ = self.prediction_gru(seed, last)  # (B, K, H)
        return {
            "future_logits": self.future_head(self.dropout(future)).squeeze(-1),  # (B, K)
            "observed_logits": self.observed_head(states).squeeze(-1),  # (B, T)
            "aux_logits": self.aux_head(states),  # (B, T, n_aux)
        }


class TemporalCNNModel(StandardisedModel):
    """cnn1d: causal dilated 1D convolutions over per-frame features, K future logits directly (action anticipation).

    Per-frame input: the standardised pedestrian features, plus (unless features is
    pedestrian_only) the context features and the masked mean of the standardised object
    spatial vectors. The future head reads the last frame's output and the mean over frames.
    """

    def __init__(self, config: ModelConfig):
        super().__init__(config)
        hidden = config.hidden_size
        self.uses_context = config.features != "pedestrian_only"
        width = config.pedestrian_dim + (config.context_dim + config.spatial_dim if self.uses_context else 0)
        self.input_layer = nn.Conv1d(width, hidden, 1)
        self.convolutions = nn.ModuleList(
            [nn.Conv1d(hidden, hidden, config.cnn_kernel, dilation=2 ** i) for i in range(config.cnn_layers)]
        )
        self.dropout = nn.Dropout(config.dropout)
        self.future_direct_head = nn.Linear(2 * hidden, config.horizon_frames)
        self.observed_head = nn.Linear(hidden, 1)
        self.aux_head = nn.Linear(hidden, len(config.aux_names))

    def forward(self, pedestrian: torch.Tensor, context: torch.Tensor, objects: torch.Tensor | None = None,
                spatial: torch.Tensor | None = None, object_mask: torch.Tensor | None = None,
                context_spatial: torch.Tensor | None = None, object_class: torch.Tensor | None = None,
                horizon_frames: int | None = None) -> dict[str, torch.Tensor]:
        """pedestrian (B, T, Dp), context (B, T, Dc), spatial (B, T, N, 8), object_mask (B, T, N) -> CONTRACT_KEYS."""
        horizon = check_horizon(self.config, horizon_frames)
        parts = [self._standardise("pedestrian", pedestrian)]
        if self.uses_context:
            mask_f = object_mask.bool().unsqueeze(-1).to(spatial.dtype)  # (B, T, N, 1)
            mean_spatial, _ = masked_pool(self._standardise("spatial", spatial), mask_f)  # (B, T, 8)
            parts += [self._standardise("context", context), mean_spatial]
        x = F.relu(self.input_layer(torch.cat(parts, dim=-1).transpose(1, 2)))  # (B, H, T)
        for convolution in self.convolutions:
            causal = F.pad(x, ((convolution.kernel_size[0] - 1) * convolution.dilation[0], 0))
            x = x + F.relu(convolution(self.dropout(causal)))  # (B, H, T), residual
        states = x.transpose(1, 2)  # (B, T, H)
        summary = torch.cat([states[:, -1], states.mean(1)], dim=-1)  # (B, 2H)
        return {
            "future_logits": self.future_direct_head(self.dropout(summary))[:, :horizon],  # (B, K)
            "observed_logits": self.observed_head(states).squeeze(-1),  # (B, T)
            "aux_logits": self.aux_head(states),  # (B, T, n_aux)
        }


def build_model(config: ModelConfig) -> StandardisedModel:
    """The network of `config.model`: graph and concat -> GraphIntentModel, gru_boxes, cnn1d."""
    if config.model in ("graph", "concat"):
        return GraphIntentModel(config)
    if config.model == "gru_boxes":
        return BoxGRUModel(config)
    if config.model == "cnn1d":
        return TemporalCNNModel(config)
    raise ValueError(f"no neural model {config.model!r}")


def initialise_from(model: nn.Module, checkpoint_path: str | Path) -> list[str]:
    """Copy every parameter and buffer of a trained run whose name and shape match into `model`.

    `checkpoint_path` is a run directory (its model.pt) or a model.pt; the paper's recipe is a
    concat run initialising a graph model (embeddings, GRUs, heads and feature statistics
    carry over; the edge functions and graph weights stay freshly initialised). Returns the
    names loaded, sorted; raises ValueError when nothing matches.
    """
    path = Path(checkpoint_path)
    if path.is_dir():
        path = path / "model.pt"
    state = torch.load(path, map_location="cpu", weights_only=True)
    source = state.get("state_dict", state) if isinstance(state, dict) else None
    if not isinstance(source, dict):
        raise ValueError(f"{path} holds no state_dict")
    target = model.state_dict()
    loaded = sorted(name for name, value in source.items()
                    if name in target and torch.is_tensor(value) and value.shape == target[name].shape)
    if not loaded:
        raise ValueError(f"no parameter of {path} matches the model by name and shape")
    model.load_state_dict({name: source[name] for name in loaded}, strict=False)
    return loaded
