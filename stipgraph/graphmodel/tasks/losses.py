"""Targets and logits -> the loss terms every task builds on: class-balancing weights and a masked
binary cross-entropy over the known targets."""

from __future__ import annotations

import numpy as np
import torch
from torch.nn import functional as F


def positive_weight(targets: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Class-balancing pos_weight = negatives / positives of the known targets (1 if undefined)."""
    values = targets[mask] if mask is not None else targets.ravel()
    positives = float((values == 1).sum())
    negatives = float((values == 0).sum())
    return negatives / positives if positives > 0 and negatives > 0 else 1.0


def masked_bce(logits: torch.Tensor, targets: torch.Tensor, mask: torch.Tensor,
               pos_weight: torch.Tensor | None) -> torch.Tensor:
    """Mean binary cross-entropy with logits over the entries where `mask` is true (0 when none is)."""
    losses = F.binary_cross_entropy_with_logits(logits, targets, pos_weight=pos_weight, reduction="none")
    mask = mask.to(losses.dtype)
    return (losses * mask).sum() / mask.sum().clamp(min=1.0)
