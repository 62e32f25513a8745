"""The neural baselines of the crossing task on the same window tensors: `gru_boxes` (a GRU on the
pedestrian features alone) and `cnn1d` (causal dilated 1D convolutions, action anticipation)."""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from stipgraph.graphmodel.settings.model import ModelConfig
from stipgraph.graphmodel.models.layers import StandardisedModel, check_horizon, masked_pool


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
