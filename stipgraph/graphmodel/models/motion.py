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


def _boxes(context_spatial: torch.Tensor) -> torch.Tensor:
    """The pedestrian's normalised box (x1, y1, x2, y2) from its context spatial vector (..., 8) -> (..., 4)."""
    image = torch.tensor([0.0, 0.0, 1.0, 1.0], dtype=context_spatial.dtype, device=context_spatial.device)
    return image - context_spatial[..., :4]


ROW_TERMS = ("centre_x", "centre_y", "offset_x", "offset_y", "width", "height", "log_width", "log_height",
             "abs_offset_x")
"""Columns of `row_terms`: what both motions difference, per row."""
_COLUMN = {name: index for index, name in enumerate(ROW_TERMS)}
_BOX_STATIC = (_COLUMN["offset_x"], _COLUMN["offset_y"], _COLUMN["log_width"], _COLUMN["log_height"])
_BOX_TRACKED = (_COLUMN["offset_x"], _COLUMN["log_height"], _COLUMN["abs_offset_x"], _COLUMN["offset_y"])


def row_terms(context_spatial: torch.Tensor) -> torch.Tensor:
    """Per row (..., 8) -> (..., 9) ROW_TERMS: the box's centre, its offset from the image centre, its width
    and height (at least 1e-3), their logs and |x offset|."""
    box = _boxes(context_spatial)
    low, high = box[..., :2], box[..., 2:]
    half = (low + high) / 2
    offset = half - 0.5
    extent = (high - low).clamp(min=1e-3)
    return torch.cat([half, offset, extent, extent.log(), offset[..., :1].abs()], dim=-1)


def _columns(values: torch.Tensor, columns: tuple[int, ...]) -> torch.Tensor:
    return values.index_select(-1, torch.tensor(columns, device=values.device))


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
    terms = row_terms(context_spatial)
    static, tracked = _columns(terms, _BOX_STATIC), _columns(terms, _BOX_TRACKED)
    return torch.cat([static] + [(tracked - _lagged(tracked, lag)) * (BOX_MOTION_FPS / lag) for lag in lags], dim=-1)


def ego_lateral(now: torch.Tensor, then: torch.Tensor) -> torch.Tensor:
    """`row_terms` rows (..., D), broadcasting -> (...): the x change from `then` to `now` less the drift driving
    forward gives a fixed point, d cx = (cx - 1/2) d log h, in box heights (a metric scale): the pedestrian's
    own sideways motion."""
    change = now - then
    drift = (now[..., _COLUMN["offset_x"]] + then[..., _COLUMN["offset_x"]]) / 2 * change[..., _COLUMN["log_height"]]
    return (change[..., _COLUMN["centre_x"]] - drift) / now[..., _COLUMN["height"]]


def _asinh(values: torch.Tensor) -> torch.Tensor:
    """asinh; in an ONNX export as sign(x) log(|x| + sqrt(x^2 + 1)), within 3e-7 of it and twice as fast in
    onnxruntime, whose Asinh kernel is not vectorised (about 90 us for 10 pedestrians' chains)."""
    if not torch.onnx.is_in_onnx_export():
        return torch.asinh(values)
    size = values.abs()
    return torch.sign(values) * torch.log(size + torch.sqrt(size * size + 1.0))


def _ego_columns(speeds: torch.Tensor, toward: torch.Tensor, summed: torch.Tensor,
                 summed_size: torch.Tensor) -> torch.Tensor:
    """speeds (..., lags), the rest (...) -> asinh of [speed, toward * speed, |speed|] per lag, then the sums."""
    toward = toward.unsqueeze(-1)
    per_lag = torch.stack([speeds, toward * speeds, speeds.abs()], dim=-1).flatten(-2)  # (..., 3 * lags), lag-major
    sums = torch.stack([summed, toward.squeeze(-1) * summed, summed_size], dim=-1)
    return _asinh(torch.cat([per_lag, sums], dim=-1))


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
    terms = row_terms(context_spatial)
    toward = -torch.sign(terms[..., _COLUMN["offset_x"]])
    speeds = torch.stack([ego_lateral(terms, _lagged(terms, lag)) for lag in lags], dim=-1)
    speeds = speeds * _per_second(lags, speeds)
    steps = ego_lateral(terms, _lagged(terms, 1))
    return _ego_columns(speeds, toward, steps.cumsum(1), steps.abs().cumsum(1))


def chain_motion(rows: torch.Tensor, first: torch.Tensor, box: bool, ego: bool) -> torch.Tensor:
    """The motion inputs at the last of `rows` (P, L + 1, 8) for chains whose windows start at row `first`
    (P, C) of them -> (P, C, box and/or ego columns): `box_motion` and `ego_motion` of each chain's window
    at its last frame, reading only the rows each lag needs (no window is rebuilt).

    The per-row terms are computed once (`row_terms`, with the ego steps' running sums beside them) and
    one gather reads each chain's row at every lag of both motions and at its first row, where its sums
    start: few kernels in an exported step.
    """
    current = rows.shape[1] - 1
    batch, chains = first.shape
    lags = sorted(set(BOX_MOTION_LAGS if box else ()) | set(EGO_MOTION_LAGS if ego else ()))
    table = row_terms(rows)  # (P, L + 1, 9)
    if ego:  # and the frame steps' sideways motion and its size, summed from the first row
        steps = F.pad(ego_lateral(table[:, 1:], table[:, :-1]), (1, 0))  # (P, L + 1): zero at the first row
        table = torch.cat([table, torch.stack([steps, steps.abs()], dim=-1).cumsum(1)], dim=-1)  # (P, L + 1, 11)
    width = table.shape[-1]
    back = torch.tensor(lags + ([current + 1] if ego else []), device=first.device)  # ego's last: `first`
    earlier = torch.maximum(first.unsqueeze(-1), current - back)  # (P, C, len(back))
    offsets = torch.arange(batch, device=first.device).view(-1, 1, 1) * table.shape[1]  # rows of the flat table
    then = table.reshape(-1, width).index_select(0, (earlier + offsets).flatten()).view(batch, chains, len(back), width)
    now = table[:, -1:].unsqueeze(1)  # (P, 1, 1, D)
    columns = []
    if box:
        picked = torch.tensor([lags.index(lag) for lag in BOX_MOTION_LAGS], device=first.device)
        change = _columns(now, _BOX_TRACKED) - _columns(then.index_select(2, picked), _BOX_TRACKED)  # (P, C, lags, 4)
        columns.append(_columns(now[:, :, 0], _BOX_STATIC).expand(-1, chains, -1))
        columns.append((change * _per_second(BOX_MOTION_LAGS, change).view(-1, 1)).flatten(-2))
    if ego:
        picked = torch.tensor([lags.index(lag) for lag in EGO_MOTION_LAGS], device=first.device)
        speeds = ego_lateral(now, then.index_select(2, picked)) * _per_second(EGO_MOTION_LAGS, rows)  # (P, C, lags)
        summed = len(ROW_TERMS)  # the running sums' columns
        sums = now[:, :, 0, summed:] - then[:, :, -1, summed:]  # (P, C, 2): summed from each chain's first row
        toward = -torch.sign(now[:, :, 0, _COLUMN["offset_x"]])  # (P, 1)
        columns.append(_ego_columns(speeds, toward, sums[..., 0], sums[..., 1]))
    return torch.cat(columns, dim=-1)
