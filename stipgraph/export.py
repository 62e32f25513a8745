"""A run folder -> its online step as a TorchScript or ONNX file, with named example inputs and outputs beside it.

Beside FILE, `<stem>.example.npz` holds named example inputs and PyTorch's outputs for them, keyed by
the file's input and output names.

The step is `graphmodel.models.online.OnlineGraphStep`; its inputs are the frame tensors the model
reads (pedestrian (P, Dp), context (P, Dc), objects (P, N, Do), spatial (P, N, 8), object_mask
(P, N) bool, context_spatial (P, 8), object_class (P, N) int64, as the model uses them), `row` (P,)
int64 (the pedestrian's row: 0 at its first frame), `state` (P, C, G, H) float32 and, with box
motion, `box_history` (P, L, 8); its outputs `future_logits` (P, K), `complete` (P,) bool,
`next_state` (and `next_box_history`). The number of pedestrians P and of object slots N may be any number
of at least 1: a frame without pedestrians has nothing to run (onnxruntime aborts on an empty batch).
A run trained with `--appearance` reads its pedestrian rows with the appearance columns last (per group,
the flags with unknown as 0, then a known column; `appearance_columns` in the result names them), and
the example gives them as flags, some pedestrians unknown.
"""

from __future__ import annotations

import importlib.util
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stipgraph.cache.schema import APPEARANCE_GROUPS
from stipgraph.errors import InputError
from stipgraph.graphmodel.models.online import OnlineGraphStep, supports_online_step
from stipgraph.graphmodel.tasks.appearance import appearance_columns, appearance_width, column_names
from stipgraph.graphmodel.training import rundir
from stipgraph.io import atomic_path, check_not_overwriting, write_atomic

FORMATS = ("torchscript", "onnx")
EXAMPLE_PEDESTRIANS = 3
ONNX_OPSET = 18
OBJECT_INPUTS = ("objects", "spatial", "object_mask", "object_class")
"""Inputs whose second axis is the object slots, dynamic in the ONNX graph like the pedestrians."""


def example_path(out: Path) -> Path:
    """`M.onnx` -> `M.example.npz` beside it."""
    out = Path(out)
    return out.with_name(f"{out.stem}.example.npz")


def online_step(checkpoint: Path, stride: int = 1) -> tuple[OnlineGraphStep, rundir.LoadedRun]:
    """The online step of a run folder's network; a run without one is an InputError."""
    run = rundir.load_run(Path(checkpoint))
    if run.network is None or not supports_online_step(run.network):
        raise InputError(f"only the graph and concat models with temporal GRUs have an online step to export; "
                         f"this run is {run.spec.name}" + ("" if run.network is None else
                                                           f" (temporal={run.network.config.temporal})"),
                         path=run.run_dir)
    obs = int(run.train.obs_frames)
    if not 1 <= stride <= obs:
        raise InputError(f"stride must be in 1..{obs} (the run observes {obs} frames), not {stride}")
    return OnlineGraphStep(run.network, obs, stride), run


def example_inputs(step: OnlineGraphStep, run: rundir.LoadedRun, count: int = EXAMPLE_PEDESTRIANS,
                   seed: int = 0) -> dict[str, torch.Tensor]:
    """Seeded example inputs of `count` pedestrians with the run's object slots, in `step.input_names` order; the
    appearance columns of a run that reads them hold flags (one orientation each, every third pedestrian unknown)."""
    inputs = step.example_inputs(count, max(int(run.config.get("max_objects") or 1), 1), seed)
    groups = tuple(getattr(run.train, "appearance_groups", ()))
    if groups:
        rng = np.random.default_rng(seed)
        flags = []
        for group in groups:
            width = len(APPEARANCE_GROUPS[group])
            values = (np.eye(width, dtype=np.int8)[rng.integers(0, width, count)] if group == "orientation"
                      else rng.integers(0, 2, (count, width)).astype(np.int8))
            values[2::3] = -1
            flags.append(values)
        inputs["pedestrian"][:, -appearance_width(groups):] = torch.from_numpy(appearance_columns(flags))
    return inputs


def _torchscript(step: OnlineGraphStep, inputs: tuple[torch.Tensor, ...], out: Path) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # torch.jit's deprecation notices and tracer remarks on constant shapes
        traced = torch.jit.trace(step, inputs, check_trace=False)
    with atomic_path(out) as temporary:
        traced.save(str(temporary))


def write_onnx(step: OnlineGraphStep, inputs: tuple[torch.Tensor, ...], out: Path) -> None:
    """`step` exported with the dynamo exporter to ONNX at `out` (atomically), any number (>= 1) of pedestrians
    and object slots;
    an InputError names the missing package when onnx or onnxscript is not installed."""
    missing = [name for name in ("onnx", "onnxscript") if importlib.util.find_spec(name) is None]
    if missing:
        raise InputError(f"export --format onnx needs the {' and '.join(missing)} package"
                         f"{'s' if len(missing) > 1 else ''} (pip install onnx onnxscript, or the dev extras)")
    pedestrians, slots = torch.export.Dim("pedestrians", min=1), torch.export.Dim("object_slots", min=1)
    dynamic = tuple({0: pedestrians, 1: slots} if name in OBJECT_INPUTS else {0: pedestrians}
                    for name in step.input_names)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        program = torch.onnx.export(step, inputs, dynamo=True, input_names=list(step.input_names),
                                    output_names=list(step.output_names), dynamic_shapes=(dynamic,),
                                    opset_version=ONNX_OPSET, verbose=False)
    with atomic_path(out) as temporary:
        program.save(str(temporary))


def _refuse_run_files(out: Path, run_dir: Path) -> None:
    """An export must not overwrite a file of the run it reads (`--out RUN/model.pt`): it would destroy the run."""
    kept = [Path(run_dir) / name for name in rundir.RUN_FILES]
    for target in (out, example_path(out)):
        check_not_overwriting(target, kept=kept)


def export(checkpoint: Path, format: str, out: Path, stride: int = 1) -> dict[str, Any]:
    """Write the online step of a run as `format` at `out` and its example beside it; returns what was written."""
    if format not in FORMATS:
        raise InputError(f"unknown export format {format!r}; expected one of {', '.join(FORMATS)}")
    step, run = online_step(checkpoint, stride)
    _refuse_run_files(Path(out), run.run_dir)
    named = example_inputs(step, run)
    inputs = tuple(named.values())
    with torch.inference_mode():
        outputs = step(*inputs)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    (_torchscript if format == "torchscript" else write_onnx)(step, inputs, out)
    arrays = {name: value.numpy() for name, value in named.items()}
    arrays.update({name: value.numpy() for name, value in zip(step.output_names, outputs)})
    example = example_path(out)
    write_atomic(example, lambda handle: np.savez(handle, **arrays))
    groups = tuple(getattr(run.train, "appearance_groups", ()))
    return {"file": out, "example": example, "inputs": step.input_names, "outputs": step.output_names,
            "chains": step.chains, "obs_frames": step.obs_frames, "horizon": run.horizon,
            "appearance": getattr(run.train, "appearance", "none"), "appearance_columns": list(column_names(groups))}
