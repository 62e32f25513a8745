"""The online step run by ONNX Runtime: the exported graph of `OnlineGraphStep`, called like the step.

At these sizes a frame is a few hundred small kernels, and ONNX Runtime dispatches each for about a
microsecond where PyTorch spends several (benchmarks/stream.py measures both); the exported graph
also keeps the prediction GRU as one fused GRU node.
"""

from __future__ import annotations

import importlib.util
import tempfile
from pathlib import Path

import numpy as np
import torch

from stipgraph.errors import InputError
from stipgraph.export import write_onnx
from stipgraph.graphmodel.models.online import OnlineGraphStep

ONNX_TYPES = {"tensor(float)": torch.float32, "tensor(double)": torch.float64, "tensor(bool)": torch.bool,
              "tensor(int64)": torch.int64}
"""ONNX tensor types of the step's outputs -> torch dtypes."""


def _onnxruntime():
    """The onnxruntime module, or one clear error where it is not installed."""
    if importlib.util.find_spec("onnxruntime") is None:
        raise InputError("the onnxruntime runtime needs the onnxruntime package (pip install onnxruntime, "
                         "or the onnx or dev extras)")
    import onnxruntime

    return onnxruntime


class OnnxRuntimeStep:
    """`step` exported to ONNX and loaded in an onnxruntime session of `threads` threads: call it with the
    step's inputs (torch tensors, `step.input_names` order) for its outputs as torch tensors."""

    def __init__(self, step: OnlineGraphStep, threads: int = 1):
        _onnxruntime()  # before the export, which takes seconds
        with tempfile.TemporaryDirectory() as folder:
            path = Path(folder) / "step.onnx"
            write_onnx(step, tuple(step.example_inputs(2, 3).values()), path)  # any P and N run: both axes dynamic
            self._open(path, step.input_names, step.output_names, threads)

    @classmethod
    def from_file(cls, path: Path, input_names: tuple[str, ...], output_names: tuple[str, ...],
                  threads: int = 1) -> OnnxRuntimeStep:
        """An exported step file (`stipgraph export --format onnx`) whose inputs are `input_names`, in that order."""
        runner = cls.__new__(cls)
        runner._open(Path(path), input_names, output_names, threads)
        found = tuple(value.name for value in runner.session.get_inputs())
        if found != tuple(input_names):
            raise InputError(f"{path}: the step's inputs are {', '.join(found)}, not {', '.join(input_names)}")
        return runner

    def _open(self, path: Path, input_names: tuple[str, ...], output_names: tuple[str, ...], threads: int) -> None:
        onnxruntime = _onnxruntime()
        self.input_names, self.output_names = tuple(input_names), tuple(output_names)
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = options.inter_op_num_threads = int(threads)
        options.execution_mode = onnxruntime.ExecutionMode.ORT_SEQUENTIAL
        self.session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])

    def _empty_outputs(self) -> tuple[torch.Tensor, ...]:
        """Each output with 0 pedestrians: its other axes as the graph declares them (0 where not fixed)."""
        declared = {value.name: value for value in self.session.get_outputs()}
        empty = []
        for name in self.output_names:
            value = declared[name]
            shape = [0] + [size if isinstance(size, int) else 0 for size in value.shape[1:]]
            dtype = ONNX_TYPES.get(value.type)
            if dtype is None:
                raise InputError(f"the exported step's output {name} has type {value.type}, which is not handled")
            empty.append(torch.zeros(shape, dtype=dtype))
        return tuple(empty)

    def __call__(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The step's outputs; a batch of no pedestrians gives empty outputs without calling the runtime (the
        exported graph takes P >= 1: onnxruntime aborts the process on an empty batch)."""
        if inputs and inputs[0].shape[0] == 0:
            return self._empty_outputs()
        feed = {name: np.ascontiguousarray(value.detach().cpu().numpy()) for name, value in zip(self.input_names, inputs)}
        return tuple(torch.from_numpy(value) for value in self.session.run(list(self.output_names), feed))
