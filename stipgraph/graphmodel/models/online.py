"""A recurrent `GraphIntentModel` -> its online step: a frame and the states in, future logits and states out.

Offline, a window of T observed frames starts every GRU at zero at its first frame. To give at
every frame exactly the prediction of the window of the last T frames ending there, each
pedestrian carries C = ceil(T / stride) staggered chains: chain slot k holds the GRU states of
the window that started at some earlier row of the track. A step first zeroes the slot whose
window starts at this row (rows that are multiples of `stride`), advances every chain by the
frame in one batched pass over (P, C), then reads out the oldest live chain: the prediction
GRU is unrolled for K steps from that chain's aggregated state only. With stride 1 (the
default) the oldest chain has seen exactly T frames from row T - 1 on; before that it is the
chain started at the track's first row, the window of every frame seen so far (`complete`
False). With stride s, complete windows end every s rows and the rows between read a window
of T - s + 1 to T frames.

Rows count a track's own frames (the rows of its cache arrays), so a track absent for a few
frames continues where it was. What does not depend on the chain is computed once per
pedestrian: the embeddings, the input projections of the pedestrian and context GRUs, the object
nodes and their first graph transform; only the last graph layer's pedestrian and context rows
are formed, and that layer's weight is folded into the aggregate GRU's input projection. The
numbers equal `GraphIntentModel.forward` on the window up to float rounding
(tests/test_graphmodel_models_online.py checks every switch the step supports).
"""

from __future__ import annotations

import math
import warnings

import torch
from torch import nn
from torch.nn import functional as F

from stipgraph.graphmodel.models.graph import GraphIntentModel, ObjectNodes
from stipgraph.graphmodel.models.layers import (
    build_full_adjacency,
    masked_pool,
    normalise_adjacency,
    switching_logits,
)
from stipgraph.graphmodel.models.motion import BOX_MOTION_LAGS, EGO_MOTION_LAGS, chain_motion
from stipgraph.graphmodel.models.summary import window_summary

FRAME_INPUTS = ("pedestrian", "context", "objects", "spatial", "object_mask", "context_spatial", "object_class")
"""One frame of the model's INPUT_KEYS: (P, Dp), (P, Dc), (P, N, Do), (P, N, 8), (P, N) bool, (P, 8), (P, N) int64."""
RECURRENT_GRUS = ("pedestrian_gru", "context_gru", "extra_context_gru", "aggregate_gru")
"""The GRUs whose states a chain carries, in the order of the state tensor's third axis (those the model has)."""


def supports_online_step(model: nn.Module) -> bool:
    """True for the networks `OnlineGraphStep` runs: graph and concat models with temporal GRUs."""
    return isinstance(model, GraphIntentModel) and bool(model.config.temporal)


def _gru_cell(gru: nn.GRU, input_gates: torch.Tensor, hidden: torch.Tensor) -> torch.Tensor:
    """One step of a one-layer `nn.GRU` from its input projection `input_gates` (..., 3H), broadcast
    against `hidden` (..., H): PyTorch's GRU equations, r and z gates first, then n."""
    hidden_gates = _rows_linear(hidden, gru.weight_hh_l0, gru.bias_hh_l0)  # (..., 3H)
    size = hidden.shape[-1]
    reset_update = torch.sigmoid(hidden_gates[..., : 2 * size] + input_gates[..., : 2 * size])  # r, z
    new = torch.addcmul(input_gates[..., 2 * size :], reset_update[..., :size], hidden_gates[..., 2 * size :]).tanh_()
    return torch.addcmul(new, reset_update[..., size:], hidden - new)  # (1 - z) n + z h


def _unroll(gru: nn.GRU, start: torch.Tensor, steps: int) -> torch.Tensor:
    """`gru` run `steps` steps from hidden state `start` (P, H) with `start` as every step's input, as the
    model's prediction GRU runs -> (P, K, H). The constant input's gates are computed once and each step
    is five small kernels: 1.3 to 1.8 times faster than `nn.GRU` for 1 to 10 pedestrians at H 32
    (TorchScript, one thread)."""
    size = start.shape[-1]
    input_gates = _input_gates(gru, start)  # (P, 3H), the same every step
    reset_update_input, new_input = input_gates[:, : 2 * size], input_gates[:, 2 * size :]
    weight, bias = gru.weight_hh_l0.t(), gru.bias_hh_l0
    hidden, outputs = start, []
    for _ in range(steps):
        hidden_gates = torch.addmm(bias, hidden, weight)  # (P, 3H)
        reset_update = torch.sigmoid(reset_update_input + hidden_gates[:, : 2 * size])
        new = torch.addcmul(new_input, reset_update[:, :size], hidden_gates[:, 2 * size :]).tanh_()
        hidden = torch.addcmul(new, reset_update[:, size:], hidden - new)
        outputs.append(hidden)
    return torch.stack(outputs, dim=1)


def _input_gates(gru: nn.GRU, values: torch.Tensor) -> torch.Tensor:
    return _rows_linear(values, gru.weight_ih_l0, gru.bias_ih_l0)


def _rows_linear(values: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
    """F.linear of (P, D) or (P, S, D) rows, S fixed (chains, future steps), as one 2-D product: exported to
    ONNX, a 2-D linear is one Gemm with its bias, a 3-D one a MatMul and an Add over every row."""
    if values.dim() != 3:
        return F.linear(values, weight, bias)
    flat = F.linear(values.reshape(-1, values.shape[-1]), weight, bias)  # (P * S, out)
    return flat.view(-1, values.shape[1], flat.shape[-1])


def _folded(input_weight: torch.Tensor, graph_weight: torch.Tensor) -> torch.Tensor:
    """The aggregate GRU's input weight (3H, width) with the last graph weight W folded into its pedestrian and
    context columns: (x W) U^T = x (U W^T)^T, one product of the rows instead of two."""
    size = graph_weight.shape[0]
    rows = input_weight[:, : 2 * size].reshape(-1, 2, size) @ graph_weight.t()  # (3H, 2, H)
    return torch.cat([rows.reshape(input_weight.shape[0], 2 * size), input_weight[:, 2 * size :]], dim=1)


def _object_terms(weights: torch.Tensor, objects: torch.Tensor) -> torch.Tensor:
    """weights (P, C, m, N) @ objects (P, 1 or C, N, H) -> (P, C, m, H); objects shared by every chain
    take one batched product per pedestrian instead of one per chain."""
    if objects.shape[1] != 1:
        return weights @ objects
    batch, chains, wanted, count = weights.shape
    return torch.bmm(weights.reshape(batch, chains * wanted, count), objects.squeeze(1)).view(batch, chains, wanted, -1)


def _mix(adjacency: torch.Tensor, rows: torch.Tensor, objects: torch.Tensor) -> torch.Tensor:
    """A Y for the first m nodes: adjacency (P, C, m, M); Y's pedestrian and context rows (P, C, R, H) and
    object rows (P, 1 or C, N, H) -> (P, C, m, H)."""
    count = rows.shape[2]
    among_rows = adjacency[..., :count].contiguous()  # (P, C, m, R): tiny products, as broadcast sums, not bmm
    mixed = among_rows[..., :1].unsqueeze(-1) * rows[:, :, :1].unsqueeze(2)  # (P, C, m, 1, H)
    for index in range(1, count):
        mixed = mixed + among_rows[..., index : index + 1].unsqueeze(-1) * rows[:, :, index : index + 1].unsqueeze(2)
    return mixed.squeeze(3) + _object_terms(adjacency[..., count:], objects)


def _layer(adjacency: torch.Tensor, rows: torch.Tensor, objects: torch.Tensor, weight: torch.Tensor,
           rows_only: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
    """One fully connected graph layer A X W: adjacency (P, C, M, M), rows (P, C, R, H) (pedestrian, context),
    objects (P, 1 or C, N, H) -> the next rows and objects (None with `rows_only`, the last layer).

    Where objects are still shared by every chain, W is applied first (one product per object
    rather than per chain); otherwise, as the model does, after mixing, and with `rows_only` only
    to the rows read out.
    """
    count = rows.shape[2]
    if objects.shape[1] == 1 and not rows_only:
        rows, objects = rows @ weight, objects @ weight
        return _mix(adjacency[:, :, :count], rows, objects), _mix(adjacency[:, :, count:], rows, objects)
    mixed = _mix(adjacency[:, :, :count] if rows_only else adjacency, rows, objects)
    if rows_only:
        return mixed @ weight, None
    return mixed[:, :, :count] @ weight, mixed[:, :, count:] @ weight


def _star_layers(rows: torch.Tensor, objects: torch.Tensor, context_weight: torch.Tensor,
                 object_weights: torch.Tensor, mask: torch.Tensor, weights: list[torch.Tensor], norm: str,
                 keep_objects: bool) -> tuple[list[torch.Tensor], torch.Tensor | None]:
    """The star graph's layers A X W in closed form, no (M, M) adjacency built: rows (P, C, 2, H) (pedestrian,
    context), objects (P, 1, N, H) shared by every chain, edge weights to the context node (P, C) and to the
    objects (P, C, N) (zero for padding), mask (P, 1, N) float -> the last layer's pedestrian and context rows
    (P, C, H) each, its weight not yet applied (the caller folds it into the next product), and, with
    `keep_objects`, its object rows (P, C, N, H).

    In `build_adjacency`'s star the pedestrian row is [1, w_c, w_j], the context row [w_c, 1], a real
    object's row [w_j, its own 1]; row normalisation divides each by its sum. Object rows are held as
    scale * raw with a per-object scale >= 0 (ReLU commutes with it), so the pedestrian's weighted sum
    over objects is one batched product and no per-chain object tensor is scaled.
    """
    pedestrian, context = rows[:, :, 0], rows[:, :, 1]  # (P, C, H) each
    context_w, object_w = context_weight.unsqueeze(-1), object_weights.unsqueeze(-1)  # (P, C, 1), (P, C, N, 1)
    if norm == "row":
        pedestrian_scale = (1.0 + context_weight + object_weights.sum(-1)).reciprocal().unsqueeze(-1)  # (P, C, 1)
        context_scale = (1.0 + context_weight).reciprocal().unsqueeze(-1)
        object_scale = mask / (object_weights + 1.0)  # (P, C, N)
    else:
        pedestrian_scale = context_scale = None
        object_scale = mask
    raw, scale = objects, None  # the layer input's objects: scale (P, C, N) * raw, scale None: 1
    for layer, weight in enumerate(weights):
        last = layer == len(weights) - 1
        coefficient = object_weights if scale is None else object_weights * scale  # (P, C, N)
        neighbours = _object_terms(coefficient.unsqueeze(2), raw).squeeze(2)  # (P, C, H): sum_j w_j x_j
        mixed_pedestrian = torch.addcmul(pedestrian + neighbours, context_w, context)
        mixed_context = torch.addcmul(context, context_w, pedestrian)
        if pedestrian_scale is not None:
            mixed_pedestrian, mixed_context = mixed_pedestrian * pedestrian_scale, mixed_context * context_scale
        if not last or keep_objects:
            transformed = raw @ weight if scale is None else scale.unsqueeze(-1) * (raw @ weight)
            raw = torch.addcmul(transformed, object_w, (pedestrian @ weight).unsqueeze(2))  # (P, C, N, H)
            scale = object_scale.expand_as(object_weights)
        if last:
            return [mixed_pedestrian, mixed_context], (scale.unsqueeze(-1) * raw if keep_objects else None)
        pedestrian, context = F.relu(mixed_pedestrian @ weight), F.relu(mixed_context @ weight)
        raw = raw.relu_()
    return [pedestrian, context], (scale.unsqueeze(-1) * raw if keep_objects else None)


class OnlineGraphStep(nn.Module):
    """The online step of a temporal graph (or concat) model, for `obs_frames` T and `stride`.

    `forward` takes the frame inputs named by `input_names` (FRAME_INPUTS the model reads, then
    `row` (P,) int64: the pedestrian's row, 0 at its first frame, `state` (P, C, G, H) and, with
    box or ego motion, `box_history` (P, L, 8): the L context_spatial rows before this one, L = 15
    for box motion, max(29, T - 1) with ego motion) and returns
    `future_logits` (P, K), `complete` (P,) bool, the next `state` (and `box_history`). Rows 0
    need no particular state: the step zeroes what a new window needs.
    """

    def __init__(self, model: GraphIntentModel, obs_frames: int, stride: int = 1):
        super().__init__()
        if not supports_online_step(model):
            raise ValueError("the online step needs a graph or concat model with temporal GRUs")
        if obs_frames < 1 or stride < 1 or stride > obs_frames:
            raise ValueError(f"need 1 <= stride <= obs_frames, got obs_frames {obs_frames}, stride {stride}")
        self.model = model.eval()
        self.config = model.config
        self.obs_frames = int(obs_frames)
        self.stride = int(stride)
        self.chains = math.ceil(self.obs_frames / self.stride)
        self.hidden = int(self.config.hidden_size)
        self.grus = tuple(name for name in RECURRENT_GRUS if hasattr(model, name))
        self.history = max(BOX_MOTION_LAGS) if self.config.box_motion else 0
        if self.config.ego_motion:  # its lags, and its sums from the window's first row
            self.history = max(self.history, max(EGO_MOTION_LAGS), self.obs_frames - 1)
        if model.wide is not None:  # the read-out window's summary: all its rows
            self.history = max(self.history, self.obs_frames - 1)
        motion = self.config.box_motion or self.config.ego_motion or model.wide is not None
        uses = ["pedestrian", "context_spatial"] if motion or model.has_edges else ["pedestrian"]
        if model.uses_context or model.wide_start is not None:
            uses.append("context")
        if model.uses_objects:
            uses += ["objects", "spatial", "object_mask"]
            if self.config.features == "with_object_class":
                uses.append("object_class")
        self.frame_inputs = tuple(name for name in FRAME_INPUTS if name in uses)
        self.input_names = self.frame_inputs + ("row", "state") + (("box_history",) if self.history else ())
        self.output_names = ("future_logits", "complete", "next_state") + (("next_box_history",) if self.history else ())
        self.eval()

    def initial_state(self, count: int) -> torch.Tensor:
        """Zero states (count, C, G, H) of `count` new pedestrians."""
        return torch.zeros(count, self.chains, len(self.grus), self.hidden)

    def initial_box_history(self, count: int) -> torch.Tensor:
        """Box histories (count, L, 8) of `count` new pedestrians (overwritten at their row 0)."""
        return torch.zeros(count, self.history, 8)

    def example_inputs(self, count: int, objects: int, seed: int = 0) -> dict[str, torch.Tensor]:
        """Seeded inputs of `count` pedestrians with `objects` object slots, by `input_names` (rows 0, T + 3, ...;
        random states): for tracing, exporting and checking an exported step. The pedestrian's box (the first
        four columns of `context_spatial` and its history) walks and grows as a tracked person's does: the
        motion inputs and the wide path divide by its height."""
        generator = torch.Generator().manual_seed(seed)
        config = self.config
        classes = max(int(config.n_object_classes or 1), 1)
        rows = self.history + 1
        low = torch.rand(count, 1, 2, generator=generator) * 0.5 + 0.2 + (
            torch.randn(count, rows, 2, generator=generator) * 0.005).cumsum(1)
        size = torch.tensor([0.04, 0.12]) * (1.0 + 0.01 * torch.arange(rows).view(1, -1, 1))
        spatial_rows = torch.randn(count, rows, 8, generator=generator) * 0.3
        spatial_rows[..., :4] = torch.tensor([0.0, 0.0, 1.0, 1.0]) - torch.cat([low, low + size], dim=-1)
        values = {
            "pedestrian": torch.randn(count, config.pedestrian_dim, generator=generator),
            "context": torch.randn(count, config.context_dim, generator=generator),
            "objects": torch.randn(count, objects, config.object_dim, generator=generator),
            "spatial": torch.randn(count, objects, 8, generator=generator) * 0.3,
            "object_mask": torch.rand(count, objects, generator=generator) > 0.3,
            "context_spatial": spatial_rows[:, -1],
            "object_class": torch.randint(0, classes, (count, objects), generator=generator),
            "row": (torch.arange(count) * (self.obs_frames + 3)) % (4 * self.obs_frames),
            "state": torch.randn(count, self.chains, len(self.grus), self.hidden, generator=generator) * 0.5,
            "box_history": spatial_rows[:, :-1],
        }
        return {name: values[name] for name in self.input_names}

    def traced(self) -> torch.jit.ScriptModule:
        """This step traced and frozen for inference (TorchScript): the same numbers, less Python per frame;
        any number of pedestrians and object slots."""
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # torch.jit's deprecation notices and tracer remarks on constant shapes
            with torch.inference_mode():
                traced = torch.jit.trace(self, tuple(self.example_inputs(2, 3).values()), check_trace=False)
            return torch.jit.optimize_for_inference(torch.jit.freeze(traced))

    def _schedule(self, row: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Per pedestrian: the slots (P, C) to zero now, each slot's rows seen before this one (P, C),
        the slot read out (P,) and whether it spans exactly T rows (P,)."""
        slots = torch.arange(self.chains, device=row.device)
        count = torch.div(row, self.stride, rounding_mode="floor")  # windows started before or at this row, minus 1
        starts_now = torch.remainder(row, self.stride) == 0
        reset = starts_now.unsqueeze(1) & (slots.unsqueeze(0) == torch.remainder(count, self.chains).unsqueeze(1))
        latest = count.unsqueeze(1) - torch.remainder(count.unsqueeze(1) - slots.unsqueeze(0), self.chains)  # (P, C)
        age = (row.unsqueeze(1) - latest * self.stride).clamp(min=0)
        first = (row - self.obs_frames + 1).clamp(min=0)
        oldest = torch.div(first + self.stride - 1, self.stride, rounding_mode="floor")  # first window still live
        read = torch.remainder(oldest, self.chains)
        complete = row - oldest * self.stride + 1 == self.obs_frames
        return reset, age, read, complete

    def _pedestrian_input(self, pedestrian: torch.Tensor, rows: torch.Tensor | None,
                          age: torch.Tensor) -> torch.Tensor:
        """The embedded pedestrian node input: (P, 1, H), or (P, C, H) with box or ego motion (each chain's
        own window start decides which of the context_spatial `rows` (P, L + 1, 8), this one last, its motion
        reads)."""
        model = self.model
        standard = model.pedestrian_columns(model._standardise("pedestrian", pedestrian))  # (P, D)
        if not (self.config.box_motion or self.config.ego_motion):
            return model.embed_pedestrian(standard).unsqueeze(1)
        first = (rows.shape[1] - 1 - age.clamp(max=rows.shape[1] - 1)).long()  # (P, C): each chain's first row
        motion = chain_motion(rows, first, self.config.box_motion, self.config.ego_motion)  # (P, C, columns)
        linear = model.embed_pedestrian[0]  # Linear then ReLU: the features' half once per pedestrian
        width = standard.shape[-1]
        own = F.linear(standard, linear.weight[:, :width], linear.bias).unsqueeze(1)  # (P, 1, H)
        return F.relu(own + F.linear(motion, linear.weight[:, width:]))

    def forward(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Inputs in `input_names` order -> outputs in `output_names` order (see the class docstring). The parts
        are those of `GraphIntentModel.forward`, for one frame of every chain."""
        named = dict(zip(self.input_names, inputs))
        model, config = self.model, self.config
        row, state = named["row"], named["state"]
        reset, age, read, complete = self._schedule(row)
        state = state * (~reset).to(state.dtype).view(*reset.shape, 1, 1)  # (P, C, G, H)
        hidden = {name: state[:, :, index] for index, name in enumerate(self.grus)}
        new: dict[str, torch.Tensor] = {}
        context_spatial = named.get("context_spatial")
        rows = self._box_rows(row, named.get("box_history"), context_spatial)  # (P, L + 1, 8) or None
        pedestrian_state = self._pedestrian_state(named["pedestrian"], rows, age, hidden, new)  # (P, C, H)
        context_input = None
        if model.uses_context:
            context_input = model.embed_context(model._standardise("context", named["context"]))  # (P, H)
        found = None
        if model.uses_objects:
            found = self._object_nodes(named, pedestrian_state.dtype)
            if config.model == "concat":
                context_input = context_input + self._union(found)
        context_state = None
        if model.uses_context:
            new["context_gru"] = _gru_cell(model.context_gru, _input_gates(model.context_gru, context_input).unsqueeze(1),
                                           hidden["context_gru"])
            context_state = new["context_gru"]  # (P, C, H)
        object_state, mask, mask_f, std_spatial = found if found is not None else (None, None, None, None)
        parts, pending = self._graph(pedestrian_state, context_state, object_state, mask, mask_f, std_spatial,
                                     named.get("spatial"), context_spatial)
        aggregated = self._aggregate(parts, pending, pedestrian_state, hidden, new)  # (P, C, H)
        next_state = torch.stack([new[name] for name in self.grus], dim=2)  # (P, C, G, H)
        last = aggregated.gather(1, read.view(-1, 1, 1).expand(-1, 1, self.hidden)).squeeze(1)  # (P, H): oldest chain
        future_logits = self._heads(last, rows, age, read, context_spatial, named.get("context"))
        outputs = (future_logits, complete, next_state)
        if rows is not None:
            outputs += (rows[:, 1:],)
        return outputs

    @staticmethod
    def _box_rows(row: torch.Tensor, history: torch.Tensor | None,
                  context_spatial: torch.Tensor | None) -> torch.Tensor | None:
        """The context_spatial rows (P, L + 1, 8) the motion inputs and the wide path read, this frame's last
        (a track's first row fills its history with itself); None where the step keeps no box history."""
        if history is None:
            return None
        first_row = (row == 0).view(-1, 1, 1)
        history = torch.where(first_row, context_spatial.unsqueeze(1).expand_as(history), history)
        return torch.cat([history, context_spatial.unsqueeze(1)], dim=1)

    def _pedestrian_state(self, pedestrian: torch.Tensor, rows: torch.Tensor | None, age: torch.Tensor,
                          hidden: dict[str, torch.Tensor], new: dict[str, torch.Tensor]) -> torch.Tensor:
        """The pedestrian node's state of every chain (P, C, H), through the pedestrian GRU where it has one."""
        model = self.model
        embedded = self._pedestrian_input(pedestrian, rows, age)  # (P, 1 or C, H)
        if "pedestrian_gru" not in hidden:
            return embedded.expand(-1, self.chains, -1)
        new["pedestrian_gru"] = _gru_cell(model.pedestrian_gru, _input_gates(model.pedestrian_gru, embedded),
                                          hidden["pedestrian_gru"])
        return new["pedestrian_gru"]

    def _object_nodes(self, named: dict[str, torch.Tensor], dtype: torch.dtype) -> ObjectNodes:
        """This frame's object nodes (P, N, ...), as `GraphIntentModel._object_nodes` forms them in eval."""
        model, config = self.model, self.config
        mask = named["object_mask"].bool()  # (P, N)
        mask_f = mask.unsqueeze(-1).to(dtype)  # (P, N, 1)
        std_spatial = model._standardise("spatial", named["spatial"]) * mask_f  # (P, N, 8)
        state = model.embed_object(model._standardise("objects", named["objects"]))  # (P, N, H)
        if config.features == "with_object_class":
            state = state + model.embed_class(named["object_class"].long().clamp(0, config.n_object_classes - 1))
        return ObjectNodes(state * mask_f, mask, mask_f, std_spatial)

    def _union(self, found: ObjectNodes) -> torch.Tensor:
        """Concat's union node (P, H) of this frame, as `GraphIntentModel._union` forms it."""
        frame = ObjectNodes(found.state.unsqueeze(1), found.mask, found.mask_f.unsqueeze(1),
                            found.std_spatial.unsqueeze(1))  # one frame in the model's layout
        return self.model._union(frame).squeeze(1)

    def _aggregate(self, parts: list[torch.Tensor], pending: torch.Tensor | None, pedestrian_state: torch.Tensor,
                   hidden: dict[str, torch.Tensor], new: dict[str, torch.Tensor]) -> torch.Tensor:
        """The aggregating GRU's next state (P, C, H) over the refined rows (the extra context GRU and the
        pedestrian skip beside them), the last graph weight folded into its input projection."""
        model, config = self.model, self.config
        if config.context_gru:
            refined_objects = parts.pop()  # (P, C, H)
            new["extra_context_gru"] = _gru_cell(model.extra_context_gru,
                                                 _input_gates(model.extra_context_gru, refined_objects),
                                                 hidden["extra_context_gru"])
            parts.append(new["extra_context_gru"])
        if config.pedestrian_skip:
            parts.append(pedestrian_state.expand(-1, self.chains, -1))
        refined = torch.cat(parts, dim=-1)  # (P, C, width)
        aggregate = model.aggregate_gru
        input_weight = aggregate.weight_ih_l0 if pending is None else _folded(aggregate.weight_ih_l0, pending)
        new["aggregate_gru"] = _gru_cell(aggregate, _rows_linear(refined, input_weight, aggregate.bias_ih_l0),
                                         hidden["aggregate_gru"])
        return new["aggregate_gru"]

    def _heads(self, last: torch.Tensor, rows: torch.Tensor | None, age: torch.Tensor, read: torch.Tensor,
               context_spatial: torch.Tensor | None, context: torch.Tensor | None) -> torch.Tensor:
        """The future logits (P, K) of the chain read out: the prediction GRU unrolled from its aggregated
        state `last` (P, H), the head, and the wide path's shifts."""
        model, config = self.model, self.config
        if torch.onnx.is_in_onnx_export():  # one fused GRU node in ONNX, faster there than the unrolled steps
            seed = last.unsqueeze(1).expand(-1, config.horizon_frames, -1).contiguous()  # (P, K, H)
            future, _ = model.prediction_gru(seed, last.unsqueeze(0))  # (P, K, H)
        else:
            future = _unroll(model.prediction_gru, last, config.horizon_frames)  # (P, K, H)
        head = (model.future_head.weight, model.future_head.bias)
        shift = None
        if model.wide is not None:  # no history when T is 1
            window_rows = context_spatial.unsqueeze(1) if rows is None else rows
            shift = model.wide_shift(self._read_summary(window_rows, age, read), context)
        if config.future_head == "switching":
            now, hazards = model.observed_head(last), _rows_linear(future, *head)  # (P, 1), (P, K, 2)
            if shift is not None:
                now, hazards = now + shift[0], hazards + shift[1]
            return switching_logits(now, hazards)
        future_logits = _rows_linear(future, *head).squeeze(-1)  # (P, K)
        return future_logits if shift is None else future_logits + shift[1]

    def _read_summary(self, rows: torch.Tensor, age: torch.Tensor, read: torch.Tensor) -> torch.Tensor:
        """`window_summary` (P, SUMMARY_DIM) of the window read out, from the context_spatial `rows` (P, L + 1, 8),
        this one last: its last T rows, those before its first row replaced by that row, and its length."""
        total = rows.shape[1]
        length = age.gather(1, read.view(-1, 1)).squeeze(1) + 1  # (P,)
        wanted = torch.arange(total - self.obs_frames, total, device=rows.device).unsqueeze(0)  # (1, T)
        index = torch.maximum(wanted, (total - length).unsqueeze(1))  # (P, T)
        window = rows.gather(1, index.unsqueeze(-1).expand(-1, -1, rows.shape[-1]))  # (P, T, 8)
        return window_summary(window, length)

    def _graph(self, pedestrian_state: torch.Tensor, context_state: torch.Tensor | None,
               object_state: torch.Tensor | None, mask: torch.Tensor | None, mask_f: torch.Tensor | None,
               std_spatial: torch.Tensor | None, spatial: torch.Tensor | None,
               context_spatial: torch.Tensor | None) -> tuple[list[torch.Tensor], torch.Tensor | None]:
        """Graph convolution over (P, C) star graphs -> the refined pedestrian, context and (with the extra
        context GRU) pooled object rows (P, C, H) each, as `GraphIntentModel.forward` reads them out, and the
        last graph weight where the star graph's pedestrian and context rows still need it (else None)."""
        model, config = self.model, self.config
        chains = self.chains
        rows = [pedestrian_state.unsqueeze(2)]
        if context_state is not None:
            rows.append(context_state.unsqueeze(2))
        adjacency = star = None
        if model.has_edges:
            hidden = self.hidden
            weight, bias = model.edge_pedestrian.weight, model.edge_pedestrian.bias
            keys = F.linear(pedestrian_state, weight[:, :hidden])  # (P, C, E): P's pedestrian half
            values = F.relu(model.edge_object(object_state))  # (P, N, E)
            spatial_part = F.linear(std_spatial, weight[:, hidden:], bias)  # (P, N, E)
            object_weights = torch.sigmoid((F.relu(keys.unsqueeze(2) + spatial_part.unsqueeze(1))
                                            * values.unsqueeze(1)).sum(-1))  # (P, C, N)
            object_weights = object_weights * mask.unsqueeze(1).to(object_weights.dtype)
            context_key = F.linear(model._standardise("context_spatial", context_spatial), weight[:, hidden:], bias)
            context_values = F.relu(_rows_linear(context_state, model.edge_context.weight, model.edge_context.bias))
            context_weight = torch.sigmoid((F.relu(keys + context_key.unsqueeze(1)) * context_values).sum(-1))  # (P, C)
            if config.graph_type == "star":
                star = (context_weight, object_weights)
            else:
                edge_weights = torch.cat([context_weight.unsqueeze(-1), object_weights], dim=-1)  # (P, C, N+1)
                chain_mask = mask.unsqueeze(1).expand(-1, chains, -1)  # (P, C, N)
                spatial_f = (spatial * mask_f).unsqueeze(1).expand(-1, chains, -1, -1)
                pairs = model._pair_weights(context_state, object_state.unsqueeze(1).expand(-1, chains, -1, -1),
                                            spatial_f, context_spatial.unsqueeze(1).expand(-1, chains, -1))
                adjacency = build_full_adjacency(edge_weights, pairs, chain_mask)
                adjacency = normalise_adjacency(adjacency, config.adjacency_norm)  # (P, C, M, M)
        weights = [model._graph_weight(layer) for layer in range(config.graph_layers if model.has_graph else 0)]
        keep_objects = bool(config.context_gru)
        rows = torch.cat(rows, dim=2)  # (P, C, R, H)
        objects = object_state.unsqueeze(1) if object_state is not None else None  # (P, 1, N, H): no chain axis yet
        if star is not None:
            parts, objects = _star_layers(rows, objects, *star, mask_f.squeeze(-1).unsqueeze(1), weights,
                                          config.adjacency_norm, keep_objects)
            pending = weights[-1] if weights else None
        else:
            for layer, weight in enumerate(weights):
                last = layer == len(weights) - 1
                if adjacency is None:
                    rows = rows @ weight
                    objects = None if objects is None else objects @ weight
                else:
                    rows, objects = _layer(adjacency, rows, objects, weight, last and not keep_objects)
                if not last:
                    rows = F.relu(rows)
                    objects = None if objects is None else objects.relu_()  # a fresh tensor after every layer
            parts, pending = list(rows.expand(-1, chains, -1, -1).unbind(2)), None
        if keep_objects:
            pooled, _ = masked_pool(objects.expand(-1, chains, -1, -1), mask_f.unsqueeze(1))  # (P, C, H)
            parts.append(pooled)
        return parts, pending
