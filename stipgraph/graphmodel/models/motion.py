"""Motion inputs derived from the pedestrian's raw `context_spatial` rows (its box in the image): box
motion and ego-compensated sideways motion, over whole windows (the model's forward) and at the last
row of every staggered chain of the online step, from the same per-row terms.

In a window, frames before its first repeat it (zero motion), so a longer history of the same
window gives the same values: that is what lets the online step read only each chain's own rows.
"""

from __future__ import annotations

import torch
from torch.nn import functional as F

BOX_MOTION_LAGS = (1, 5, 15)
"""Frame lags of `box_motion`'s backward differences."""
BOX_MOTION_FPS = 30.0
"""Frames per second both motions assume when they turn per-frame changes into per-second ones."""
BOX_MOTION_DIM = 4 + 4 * len(BOX_MOTION_LAGS)
"""Columns of `box_motion`."""
EGO_MOTION_LAGS = (1, 5, 10, 20, 29)
"""Frame lags of `ego_motion`'s speeds."""
EGO_MOTION_DIM = 3 * len(EGO_MOTION_LAGS) + 3
"""Columns of `ego_motion`."""
Terms = tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]


def _boxes(context_spatial: torch.Tensor) -> torch.Tensor:
    """The pedestrian's normalised box (x1, y1, x2, y2) from its context spatial vector (..., 8) -> (..., 4)."""
    image = torch.tensor([0.0, 0.0, 1.0, 1.0], dtype=context_spatial.dtype, device=context_spatial.device)
    return image - context_spatial[..., :4]


def box_terms(context_spatial: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per row (..., 8) -> (static (..., 4): centre offset x, y from the image centre, log width, log height;
    tracked (..., 4): x offset, log height, |x offset|, y offset, the terms `box_motion` differences)."""
    box = _boxes(context_spatial)
    offset = (box[..., :2] + box[..., 2:]) / 2 - 0.5
    size = (box[..., 2:] - box[..., :2]).clamp(min=1e-3).log()
    tracked = torch.stack([offset[..., 0], size[..., 1], offset[..., 0].abs(), offset[..., 1]], dim=-1)
    return torch.cat([offset, size], dim=-1), tracked


def _lagged(values: torch.Tensor, lag: int) -> torch.Tensor:
    """values (B, T, ...) shifted `lag` frames later along T, the first frame repeated before the window."""
    frames = values.shape[1]
    return torch.cat([values[:, :1].expand(-1, min(lag, frames), *values.shape[2:]), values[:, : max(frames - lag, 0)]],
                     dim=1)


def box_motion(context_spatial: torch.Tensor, lags: tuple[int, ...] = BOX_MOTION_LAGS) -> torch.Tensor:
    """Motion of the pedestrian's box against the image centre line, (B, T, 8) -> (B, T, 4 + 4 * len(lags)).

    The box's centre offset from the image centre (x, y), log width and log height, then per lag L
    the per-second change (at 30 frames per second) over the last L frames of the x offset, of the
    log height, of the distance |x offset| (negative: approaching the centre line, where the car
    drives) and of the y offset.
    """
    static, tracked = box_terms(context_spatial)
    return torch.cat([static] + [(tracked - _lagged(tracked, lag)) * (BOX_MOTION_FPS / lag) for lag in lags], dim=-1)


def ego_terms(context_spatial: torch.Tensor) -> Terms:
    """Per row (..., 8) -> (box centre x, box height, log height, centre x offset), each (...)."""
    box = _boxes(context_spatial)
    centre = (box[..., 0] + box[..., 2]) / 2
    height = (box[..., 3] - box[..., 1]).clamp(min=1e-3)
    return centre, height, height.log(), centre - 0.5


def ego_lateral(now: Terms, then: Terms) -> torch.Tensor:
    """The x change from `then` to `now` less the drift driving forward gives a fixed point, d cx = (cx - 1/2)
    d log h, in box heights (a metric scale): the pedestrian's own sideways motion."""
    drift = (now[3] + then[3]) / 2 * (now[2] - then[2])
    return (now[0] - then[0] - drift) / now[1]


def _ego_columns(speeds: torch.Tensor, toward: torch.Tensor, summed: torch.Tensor,
                 summed_size: torch.Tensor) -> torch.Tensor:
    """speeds (..., lags), the rest (...) -> asinh of [speed, toward * speed, |speed|] per lag, then the sums."""
    toward = toward.unsqueeze(-1)
    per_lag = torch.stack([speeds, toward * speeds, speeds.abs()], dim=-1).flatten(-2)  # (..., 3 * lags), lag-major
    sums = torch.stack([summed, toward.squeeze(-1) * summed, summed_size], dim=-1)
    return torch.asinh(torch.cat([per_lag, sums], dim=-1))


def _per_second(lags: tuple[int, ...], like: torch.Tensor) -> torch.Tensor:
    """(lags,) factors turning a change over each lag into one per second."""
    return torch.tensor([BOX_MOTION_FPS / lag for lag in lags], dtype=like.dtype, device=like.device)


def ego_motion(context_spatial: torch.Tensor, lags: tuple[int, ...] = EGO_MOTION_LAGS) -> torch.Tensor:
    """The pedestrian's own sideways motion, ego motion removed, (B, T, 8) -> (B, T, 3 * len(lags) + 3).

    A car driving forward makes a standing pedestrian's box drift from the image centre in
    proportion to its offset and to the box's growth; `ego_lateral` removes that drift. Per lag
    L: that motion over the last L frames per second (at 30 fps), its component toward the
    image's vertical centre line (the sign of the current offset) and its size; then the frame
    steps summed from the window's first frame: net, toward the centre line, and in size. asinh:
    about linear at walking speeds, logarithmic for the jitter of tiny boxes.
    """
    terms = ego_terms(context_spatial)
    toward = -torch.sign(terms[3])
    speeds = torch.stack([ego_lateral(terms, tuple(_lagged(t, lag) for t in terms)) for lag in lags], dim=-1)
    speeds = speeds * _per_second(lags, speeds)
    steps = ego_lateral(terms, tuple(_lagged(t, 1) for t in terms))
    return _ego_columns(speeds, toward, steps.cumsum(1), steps.abs().cumsum(1))


def chain_motion(rows: torch.Tensor, first: torch.Tensor, box: bool, ego: bool) -> torch.Tensor:
    """The motion inputs at the last of `rows` (P, L + 1, 8) for chains whose windows start at row `first`
    (P, C) of them -> (P, C, box and/or ego columns): `box_motion` and `ego_motion` of each chain's window
    at its last frame, reading only the rows each lag needs (no window is rebuilt), all lags in one gather."""
    current = rows.shape[1] - 1
    batch, chains = first.shape
    columns = []

    def lagged_rows(values: torch.Tensor, lags: tuple[int, ...]) -> torch.Tensor:
        """values (P, L + 1, D) at each chain's row `lag` before the last, or its first row -> (P, C, lags, D)."""
        earlier = torch.maximum(first.unsqueeze(-1), current - torch.tensor(lags, device=first.device))  # (P, C, lags)
        offsets = torch.arange(batch, device=first.device).view(-1, 1, 1) * values.shape[1]  # rows of the flat table
        found = values.reshape(-1, values.shape[-1]).index_select(0, (earlier + offsets).flatten())
        return found.view(batch, chains, len(lags), values.shape[-1])

    if box:
        static, tracked = box_terms(rows)  # (P, L + 1, 4) each
        columns.append(static[:, -1:].expand(-1, chains, -1))
        change = tracked[:, -1:].unsqueeze(1) - lagged_rows(tracked, BOX_MOTION_LAGS)  # (P, C, lags, 4)
        columns.append((change * _per_second(BOX_MOTION_LAGS, change).view(-1, 1)).flatten(-2))
    if ego:
        terms = torch.stack(ego_terms(rows), dim=-1)  # (P, L + 1, 4)
        now = tuple(terms[:, -1:, None, index] for index in range(4))  # (P, 1, 1) each: broadcast
        then = lagged_rows(terms, EGO_MOTION_LAGS).unbind(-1)  # (P, C, lags) each
        speeds = ego_lateral(now, then)
        speeds = speeds * _per_second(EGO_MOTION_LAGS, speeds)
        steps = F.pad(ego_lateral(tuple(terms[:, 1:].unbind(-1)), tuple(terms[:, :-1].unbind(-1))), (1, 0))
        sums = torch.stack([steps.cumsum(1), steps.abs().cumsum(1)], dim=-1)  # (P, L + 1, 2): a chain's are differences
        sums = sums[:, -1:] - sums.gather(1, first.unsqueeze(-1).expand(-1, -1, 2))  # (P, C, 2)
        columns.append(_ego_columns(speeds, -torch.sign(now[3].squeeze(-1)), sums[..., 0], sums[..., 1]))
    return torch.cat(columns, dim=-1)
