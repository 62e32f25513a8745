"""`stipgraph export`: the online step of a graph run as TorchScript and ONNX; both reproduce PyTorch within
1e-4 on the example written beside the file (keys = the file's input and output names) and on another number
of pedestrians and object slots; one-line refusals (a model without an online step, onnx or onnxruntime missing,
an unknown format)."""

from __future__ import annotations

import importlib.util
import shutil

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from support.online_runs import train_run

from stipgraph.cli import main
from stipgraph.errors import InputError
from stipgraph.export import example_inputs, example_path, online_step
from stipgraph.online import OnlinePredictor

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def run_dir(tiny_cache, tmp_path_factory):
    """A graph run with box and ego motion (its step carries a box history too; ONNX writes its asinh out), the
    switching head and its wide path (the read-out window's summary)."""
    return train_run(tiny_cache, tmp_path_factory.mktemp("export"), box_motion=True, ego_motion=True,
                     future_head="switching", wide=True)


def invoke(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def reference(run_dir, count, seed):
    step, run = online_step(run_dir)
    inputs = example_inputs(step, run, count, seed)
    with torch.inference_mode():
        outputs = step(*inputs.values())
    return step, inputs, dict(zip(step.output_names, (value.numpy() for value in outputs)))


def assert_close(found: dict, expected: dict) -> None:
    for name, value in expected.items():
        assert np.asarray(found[name]).shape == value.shape, name
        if value.dtype == bool:
            assert np.array_equal(found[name], value), name
        else:
            assert np.abs(np.asarray(found[name], np.float64) - value).max() < 1e-4, name


def test_torchscript_reproduces_pytorch(run_dir, tmp_path):
    out = tmp_path / "step.pt"
    result = invoke("export", "--checkpoint", run_dir, "--format", "torchscript", "--out", out)
    assert result.exit_code == 0, (result.output, result.exception)
    step, _, _ = reference(run_dir, 1, 0)
    example = dict(np.load(example_path(out)))
    assert set(example) == set(step.input_names) | set(step.output_names)
    assert "box_history" in example and example["state"].shape[1] == step.chains
    module = torch.jit.load(str(out))
    with torch.inference_mode():
        found = module(*[torch.from_numpy(example[name]) for name in step.input_names])
    assert_close(dict(zip(step.output_names, (v.numpy() for v in found))),
                 {name: example[name] for name in step.output_names})
    _, inputs, expected = reference(run_dir, 5, 1)
    with torch.inference_mode():
        found = module(*inputs.values())
    assert_close(dict(zip(step.output_names, (v.numpy() for v in found))), expected)


@pytest.mark.slow
def test_onnx_reproduces_pytorch(run_dir, tmp_path):
    import onnxruntime

    out = tmp_path / "M.onnx"
    result = invoke("export", "--checkpoint", run_dir, "--format", "onnx", "--out", out)
    assert result.exit_code == 0, (result.output, result.exception)
    assert (tmp_path / "M.example.npz").exists()
    session = onnxruntime.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    inputs = [item.name for item in session.get_inputs()]
    outputs = [item.name for item in session.get_outputs()]
    example = dict(np.load(tmp_path / "M.example.npz"))
    assert set(example) == set(inputs) | set(outputs)
    found = session.run(outputs, {name: example[name] for name in inputs})
    assert_close(dict(zip(outputs, found)), {name: example[name] for name in outputs})
    _, named, expected = reference(run_dir, 5, 1)
    found = session.run(outputs, {name: value.numpy() for name, value in named.items()})
    assert_close(dict(zip(outputs, found)), expected)
    step, run = online_step(run_dir)  # more object slots than the run's: the slots axis is dynamic too
    more = step.example_inputs(4, max(int(run.config.get("max_objects") or 1), 1) + 3, seed=2)
    with torch.inference_mode():
        expected = dict(zip(step.output_names, (value.numpy() for value in step(*more.values()))))
    found = session.run(outputs, {name: value.numpy() for name, value in more.items()})
    assert_close(dict(zip(outputs, found)), expected)


def one_line_failure(result, needle):
    assert result.exit_code == 2, result.output
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and needle in lines[0], result.stderr


def test_refusals(run_dir, tiny_cache, tmp_path, monkeypatch):
    cnn = train_run(tiny_cache, tmp_path / "cnn", model="cnn1d")
    one_line_failure(invoke("export", "--checkpoint", cnn, "--format", "torchscript", "--out", tmp_path / "c.pt"),
                     "online step")
    one_line_failure(invoke("export", "--checkpoint", run_dir, "--format", "torchscript", "--out", tmp_path / "s.pt",
                            "--stride", 11), "stride")
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "onnx" else real(name, *a))
    one_line_failure(invoke("export", "--checkpoint", run_dir, "--format", "onnx", "--out", tmp_path / "m.onnx"),
                     "needs the onnx package")
    assert not (tmp_path / "m.onnx").exists() and not (tmp_path / "c.pt").exists()
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "onnxruntime" else real(name, *a))
    with pytest.raises(InputError, match="needs the onnxruntime package"):
        OnlinePredictor.load(run_dir, 1920, 1080, onnxruntime=True)


def test_export_never_overwrites_the_runs_own_files(run_dir, tmp_path):
    own = tmp_path / "own"
    shutil.copytree(run_dir, own)
    before = {p.name: p.read_bytes() for p in own.iterdir() if p.is_file()}
    one_line_failure(invoke("export", "--checkpoint", own, "--format", "torchscript", "--out", own / "model.pt"),
                     "is a file of a run")
    assert {p.name: p.read_bytes() for p in own.iterdir() if p.is_file()} == before
    done = invoke("export", "--checkpoint", own, "--format", "torchscript", "--out", own / "step.pt")
    again = invoke("export", "--checkpoint", own, "--format", "torchscript", "--out", own / "step.pt")
    assert done.exit_code == again.exit_code == 0, again.output  # a file of its own beside the run is fine


@pytest.mark.slow
def test_the_package_imports_without_onnx():
    import subprocess
    import sys

    code = ("import sys\nfor name in ('onnx', 'onnxruntime', 'onnxscript'):\n    sys.modules[name] = None\n"
            "import stipgraph.export, stipgraph.online, stipgraph.cli\nprint('ok')")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr
