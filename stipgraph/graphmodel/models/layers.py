"""Tensor building blocks of the crossing networks: star and fully connected adjacencies (the paper's
A, optionally row-normalised), pairwise spatial vectors, masked pooling, the two-state switching head's
probabilities, and the train-split standardisation every network shares."""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from stipgraph.graphmodel.settings.model import ModelConfig

FEATURE_STATS = ("pedestrian", "context", "objects", "spatial", "context_spatial")
"""Inputs standardised inside the model by train-split mean/std buffers."""
SWITCH_BIAS = -4.0
"""Initial hazard logit of the switching head: about 2% of starting or stopping per frame."""
SWITCH_EPSILON = 1e-5
"""Switching probabilities are clipped to [eps, 1 - eps] before they become logits."""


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
            self._store_stats(name, *stats[name])

    @torch.no_grad()
    def _store_stats(self, name: str, mean, std) -> None:
        """Copy a mean/std into the `{name}_mean`/`{name}_std` buffers that `_standardise(name, ...)` reads; std < 1e-6
        becomes 1."""
        std = torch.as_tensor(std, dtype=torch.float32)
        getattr(self, f"{name}_mean").copy_(torch.as_tensor(mean, dtype=torch.float32))
        getattr(self, f"{name}_std").copy_(torch.where(std < 1e-6, torch.ones_like(std), std))

    def _standardise(self, name: str, values: torch.Tensor) -> torch.Tensor:
        return (values - getattr(self, f"{name}_mean")) / getattr(self, f"{name}_std")
