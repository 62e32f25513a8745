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


class OnnxRuntimeStep:
    """`step` exported to ONNX and loaded in an onnxruntime session of `threads` threads: call it with the
    step's inputs (torch tensors, `step.input_names` order) for its outputs as torch tensors."""

    def __init__(self, step: OnlineGraphStep, threads: int = 1):
        if importlib.util.find_spec("onnxruntime") is None:
            raise InputError("the onnxruntime runtime needs the onnxruntime package (pip install onnxruntime, "
                             "or the onnx or dev extras)")
        import onnxruntime

        self.input_names, self.output_names = step.input_names, step.output_names
        with tempfile.TemporaryDirectory() as folder:
            path = Path(folder) / "step.onnx"
            write_onnx(step, tuple(step.example_inputs(2, 3).values()), path)  # any P and N run: both axes dynamic
            options = onnxruntime.SessionOptions()
            options.intra_op_num_threads = options.inter_op_num_threads = int(threads)
            options.execution_mode = onnxruntime.ExecutionMode.ORT_SEQUENTIAL
            self.session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])

    def __call__(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        feed = {name: np.ascontiguousarray(value.detach().cpu().numpy()) for name, value in zip(self.input_names, inputs)}
        return tuple(torch.from_numpy(value) for value in self.session.run(list(self.output_names), feed))
