"""A window's box-motion summary in torch: the pedestrian's raw `context_spatial` rows (B, T, 8) -> (B, SUMMARY_DIM),
the features of `classical.motion_features` and `classical.ego_lateral_features` (boosted_switching's recogniser)
for the graph model's wide path, the same numbers in float32.

A window may be shorter than its T rows (the online step's first frames of a track): with `length` n, only
its last n rows are the window and the rows before them repeat the first of those, motion.py's convention,
so the summary equals that of the n-row window alone.
"""

from __future__ import annotations

import torch

from stipgraph.graphmodel.models.classical import EGO_LATERAL_LAGS, MOTION_LAGS

SUMMARY_DIM = 12 + 4 * len(MOTION_LAGS) + 8 + 3 * len(EGO_LATERAL_LAGS) + 3
"""Columns of `window_summary`: box motion (40), then the ego-compensated lateral motion (18)."""


_LAGS = tuple(sorted(set(MOTION_LAGS) | set(EGO_LATERAL_LAGS)))
"""Every lag either part differences over, read in one gather."""
_MOTION = [_LAGS.index(lag) for lag in MOTION_LAGS]
_EGO = [_LAGS.index(lag) for lag in EGO_LATERAL_LAGS]
_CX, _LOG_H, _OFFSET, _LOG_W = 0, 4, 5, 6
"""Columns of the per-row table: cx, cy, w, h, log h, the x offset from the image centre, log w."""


def window_summary(context_spatial: torch.Tensor, length: torch.Tensor | None = None) -> torch.Tensor:
    """Box motion of each window's observed frames (B, T, 8) -> (B, SUMMARY_DIM).

    The last box and its shape, its velocities over several lags, acceleration, the jitter and range of
    its centre (see `classical.motion_features`), and the sideways motion with the ego vehicle's forward
    motion removed (`classical.ego_lateral_features`). `length` (B,) int64: the window's rows (the last
    ones, see the module docstring); None: all T. A window of one row has zero motion. Every lag is read
    in one gather and each part is a few whole-tensor operations: few kernels in an exported online step.
    """
    image = torch.tensor([0.0, 0.0, 1.0, 1.0], dtype=context_spatial.dtype, device=context_spatial.device)
    boxes = image - context_spatial[..., :4]  # (B, T, 4)
    batch, frames = boxes.shape[:2]
    centre, extent = (boxes[..., :2] + boxes[..., 2:]) / 2, boxes[..., 2:] - boxes[..., :2]
    sizes = extent.clamp(min=1e-3)  # (B, T, 2): w, h, as the logs and divisions use them
    logs = sizes.log()
    table = torch.cat([centre, extent, logs[..., 1:], centre[..., :1] - 0.5, logs[..., :1]], dim=-1)  # (B, T, 7)
    last = table[:, -1]  # (B, 7)
    shape = torch.stack([last[:, _LOG_W] - last[:, _LOG_H], last[:, _OFFSET].abs(), 1.0 - boxes[:, -1, 3]], dim=1)
    columns = [boxes[:, -1], last[:, :5], shape]
    if frames < 2:
        return torch.cat(columns + [boxes.new_zeros(batch, SUMMARY_DIM - 12)], dim=1)
    if length is None:
        length = torch.full((batch,), frames, dtype=torch.long, device=boxes.device)
    steps_seen = (length.clamp(min=1, max=frames) - 1).to(torch.long)  # (B,) frame steps inside the window
    wanted = torch.tensor(_LAGS, dtype=torch.long, device=boxes.device)
    lags = torch.minimum(steps_seen.unsqueeze(1), wanted).clamp(min=1)  # (B, lags): at most back to the first row
    then = table.gather(1, (frames - 1 - lags).unsqueeze(-1).expand(-1, -1, table.shape[-1]))  # (B, lags, 7)
    rates = (last.unsqueeze(1) - then) * lags.to(boxes.dtype).reciprocal().unsqueeze(-1)  # per frame step
    motion = rates.index_select(1, torch.tensor(_MOTION, device=boxes.device))[..., :4]  # (B, 5, 4)
    steps = table[:, 1:] - table[:, :-1]  # (B, T-1, 7): zero before the window
    half = torch.div(steps_seen, 2, rounding_mode="floor").clamp(min=1)
    earlier = steps.gather(1, (frames - 1 - half).view(-1, 1, 1).expand(-1, 1, steps.shape[-1])).squeeze(1)
    count = steps_seen.clamp(min=1).to(boxes.dtype).unsqueeze(1)  # (B, 1)
    centre_steps = steps[..., :2]
    mean = centre_steps.sum(dim=1) / count
    spread = (centre_steps.square().sum(dim=1) / count - mean.square()).clamp(min=0).sqrt()
    columns += [motion.flatten(1), (steps[:, -1] - earlier)[:, :4], spread, centre.amax(dim=1) - centre.amin(dim=1)]
    toward = -torch.sign(last[:, _OFFSET : _OFFSET + 1])  # (B, 1)
    ego = torch.tensor(_EGO, device=boxes.device)
    ego_rates, ego_then = rates.index_select(1, ego), then.index_select(1, ego)  # (B, ego lags, 7) each
    drift = (last[:, _OFFSET : _OFFSET + 1] + ego_then[..., _OFFSET]) / 2 * ego_rates[..., _LOG_H]
    speed = (ego_rates[..., _CX] - drift) / sizes[:, -1:, 1]  # (B, ego lags)
    columns.append(torch.stack([speed, toward * speed, speed.abs()], dim=-1).flatten(1))
    offsets = table[..., _OFFSET]
    sideways = (steps[..., _CX] - (offsets[:, 1:] + offsets[:, :-1]) / 2 * steps[..., _LOG_H]) / sizes[:, 1:, 1]
    total = sideways.sum(dim=1, keepdim=True)
    columns += [total, toward * total, sideways.abs().sum(dim=1, keepdim=True)]
    return torch.cat(columns, dim=1)
