"""A run folder <-> what it holds: config.json, the kept model (torch weights, or a classical estimator in
skops' safe format), the resume state, and a predictor rebuilt from them. Nothing in a run folder is
unpickled: torch files load with `weights_only=True`, skops files with an explicit list of types, and
a folder whose files are not what its config says is refused."""

from __future__ import annotations

import dataclasses
import json
import pickle
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import skops.io as skops_io
import torch

from stipgraph.errors import InputError, reason
from stipgraph.graphmodel.training import engine
from stipgraph.graphmodel.settings import registry
from stipgraph.graphmodel.scoring.calibrate import CALIBRATION_FILE, logits_from_probabilities
from stipgraph.graphmodel.models import classical
from stipgraph.graphmodel.training.runlog import LOG_FILE, METRICS_FILE, TENSORBOARD_DIR
from stipgraph.io import atomic_path, sha256_file, write_atomic

CONFIG_FILE = "config.json"
CHECKPOINT_FILE = "model.pt"
"""The kept network of a neural run: `{"state_dict", "config", "epoch"}`."""
ESTIMATOR_FILE = "model.skops"
"""The fitted estimators of a classical run: `{"config", "fitted"}` in skops' format."""
LAST_FILE = "last.pt"
RUN_FILES = (CONFIG_FILE, CHECKPOINT_FILE, ESTIMATOR_FILE, LAST_FILE, CALIBRATION_FILE, METRICS_FILE, LOG_FILE,
             TENSORBOARD_DIR)
"""What training writes in a run folder (a fresh run sets an earlier run's aside until it finishes: run_replace)."""
PICKLE_FILES = ("model.joblib", "model.pkl", "model.pickle")
"""Estimator files of older versions (pickles, which can carry code): refused, never loaded."""
TRUSTED_ESTIMATOR_TYPES = ("sklearn.ensemble._hist_gradient_boosting.predictor.TreePredictor",)
"""Types a classical run's skops file may hold beyond skops' defaults (numpy, builtins, scikit-learn
estimators): the tree arrays of gradient boosting. Anything else in the file refuses it."""

Predictor = Callable[[Any, int], dict[str, np.ndarray]]
"""(samples, horizon) -> the task's outputs of every window (e.g. future_logits (W, K))."""


def save_torch(obj: Any, path: Path) -> Path:
    """torch.save `obj` to `path` atomically."""
    return write_atomic(path, lambda handle: torch.save(obj, handle))


def run_paths(checkpoint: Path) -> tuple[Path, Path]:
    """(run directory, its config.json) of a run directory or of a file inside one."""
    checkpoint = Path(checkpoint)
    run_dir = checkpoint.parent if checkpoint.is_file() else checkpoint
    return run_dir, run_dir / CONFIG_FILE


def read_run_config(config_path: Path) -> dict[str, Any]:
    """config.json of a run, with its `train` section and a model the registry knows."""
    if not config_path.parent.exists():
        raise InputError("no such run folder; give the folder `stipgraph train --out` wrote", path=config_path.parent)
    if not config_path.is_file():
        raise InputError("missing; is this a run directory written by `stipgraph train`?", path=config_path)
    try:
        run_config = json.loads(config_path.read_text())
    except (OSError, ValueError) as error:
        raise InputError(f"not a readable run config ({error})", path=config_path) from None
    if not isinstance(run_config, dict) or not isinstance(run_config.get("train"), dict):
        raise InputError("run config lacks 'train'", path=config_path)
    for key in ("model", "cache"):
        if key not in run_config:
            raise InputError(f"run config lacks {key!r}", path=config_path)
    try:
        registry.get(run_config["train"].get("model"))
    except InputError as error:
        raise InputError(error.detail, path=config_path) from None
    return run_config


def train_config(run_config: dict[str, Any], path: Path):
    """The run's training config, as its task's config class."""
    spec = registry.get(run_config["train"].get("model"))
    try:
        return spec.task.config_class.from_dict(run_config["train"])
    except (TypeError, ValueError) as error:
        raise InputError(f"run config 'train' does not fit this version of stipgraph ({error})", path=path) from None


def model_config_from(spec: registry.ModelSpec, data: Any, path: Path) -> Any:
    """The model config of a run; unknown fields, missing required ones or bad values are one error."""
    if not isinstance(data, dict):
        raise InputError("the run's model config is not a mapping", path=path)
    fields = dataclasses.fields(spec.config)
    known = {f.name for f in fields}
    required = {f.name for f in fields if f.default is dataclasses.MISSING
                and f.default_factory is dataclasses.MISSING}
    unknown = sorted(set(data) - known)
    if unknown:
        raise InputError(f"the run's model config has fields this version of stipgraph does not know: "
                         f"{', '.join(unknown)} (a newer version, or a model switch this code lacks)", path=path)
    missing = sorted(required - set(data))
    if missing:
        raise InputError(f"the run's model config lacks required fields: {', '.join(missing)}", path=path)
    try:
        return spec.config.from_dict(data)
    except (TypeError, ValueError) as error:
        raise InputError(f"bad model config ({error})", path=path) from None


def read_checkpoint(run_dir: Path, run_config: dict[str, Any]) -> tuple[dict, Path]:
    """model.pt of a neural run (weights_only), checked against config.json."""
    model_path = run_dir / CHECKPOINT_FILE
    if not model_path.is_file():
        raise InputError("missing; is this a run directory written by `stipgraph train`?", path=model_path)
    state = load_weights(model_path)
    if (not isinstance(state, dict) or not {"state_dict", "config", "epoch"} <= set(state)
            or not isinstance(state["config"], dict)):
        raise InputError("checkpoint lacks state_dict/config/epoch", path=model_path)
    _check_same_config(state["config"], run_config, run_dir, CHECKPOINT_FILE)
    return state, model_path


def load_weights(path: Path) -> Any:
    """torch.load of a weights file, tensors and plain containers only; a pickle of Python objects, a
    TorchScript archive or a damaged file is one InputError line (never torch's advice to unpickle it)."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # torch's remark on TorchScript archives: the error below says it
            return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises many types for a corrupt or foreign file
        text = str(error)
        if isinstance(error, pickle.UnpicklingError) and "can still be loaded" in text:
            problem = ("holds pickled Python objects, not only weights; stipgraph never unpickles them (they can run "
                       "code): train the run again")
        elif "TorchScript" in text:
            problem = "is a TorchScript archive (what `stipgraph export` writes), not a run's weights"
        elif isinstance(error, pickle.UnpicklingError):
            problem = "not a readable checkpoint (damaged, or not a torch file)"
        else:
            problem = f"not a readable checkpoint ({type(error).__name__}: {reason(error)})"
        raise InputError(problem, path=path) from None


def _check_same_config(stored: dict[str, Any], run_config: dict[str, Any], run_dir: Path, name: str) -> None:
    for key in ("train", "model", "cache"):
        if stored.get(key) != run_config[key]:
            raise InputError(f"{CONFIG_FILE} and {name} disagree on {key!r}; one of them was replaced", path=run_dir)


def build_network(spec: registry.ModelSpec, model_config: Any) -> torch.nn.Module:
    """The untrained network of a neural model spec."""
    return spec.build(model_config)


def load_network(spec: registry.ModelSpec, state: dict, path: Path) -> torch.nn.Module:
    """Rebuild the network of a checkpoint dict and load its weights (train-split stats included)."""
    model = build_network(spec, model_config_from(spec, state["config"]["model"], path))
    try:
        model.load_state_dict(state["state_dict"])
    except (RuntimeError, KeyError, ValueError) as error:
        first = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise InputError(f"weights do not fit the checkpoint's model config ({first})", path=path) from None
    return model.eval()


def save_estimator(path: Path, run_config: dict[str, Any], fitted: dict[str, Any]) -> Path:
    """A classical run's fitted estimators and its config, in skops' format, atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as temporary:
        skops_io.dump({"config": run_config, "fitted": fitted}, temporary)
    return path


def load_estimator(run_dir: Path, run_config: dict[str, Any]) -> tuple[dict[str, Any], Path]:
    """The fitted estimators of a classical run, checked: only expected types, and config.json's config."""
    path = run_dir / ESTIMATOR_FILE
    if not path.is_file():
        raise InputError("missing; is this a classical run directory written by `stipgraph train`?", path=path)
    try:
        untrusted = skops_io.get_untrusted_types(file=path)
    except Exception as error:  # skops raises several types for a damaged or foreign file
        raise InputError(f"not a readable skops file ({reason(error)})", path=path) from None
    unexpected = sorted(set(untrusted) - set(TRUSTED_ESTIMATOR_TYPES))
    if unexpected:
        raise InputError(f"holds types a classical run never has ({', '.join(unexpected[:3])}); refused", path=path)
    try:
        payload = skops_io.load(path, trusted=list(untrusted))
    except Exception as error:
        raise InputError(f"not a readable skops file ({reason(error)})", path=path) from None
    if not isinstance(payload, dict) or not isinstance(payload.get("config"), dict) or "fitted" not in payload:
        raise InputError("not a classical run's estimator file (no config and fitted estimators)", path=path)
    _check_same_config(payload["config"], run_config, run_dir, ESTIMATOR_FILE)
    return payload["fitted"], path


def initialise_from(model: torch.nn.Module, checkpoint_path: str | Path) -> list[str]:
    """Copy every parameter and buffer of a trained run whose name and shape match into `model`.

    `checkpoint_path` is a run directory (its model.pt) or a model.pt; the paper's recipe is a
    concat run initialising a graph model (embeddings, GRUs, heads and feature statistics
    carry over; the edge functions and graph weights stay freshly initialised). Returns the
    names loaded, sorted; raises ValueError when nothing matches (and, through `load_weights`, one
    InputError for a pickle of Python objects, a TorchScript archive or a file that is not a torch file).
    """
    path = Path(checkpoint_path)
    if path.is_dir():
        path = path / CHECKPOINT_FILE
    state = load_weights(path)
    source = state.get("state_dict", state) if isinstance(state, dict) else None
    if not isinstance(source, dict):
        raise ValueError(f"{path} holds no state_dict")
    target = model.state_dict()
    loaded = sorted(name for name, value in source.items()
                    if name in target and torch.is_tensor(value) and value.shape == target[name].shape)
    if not loaded:
        raise ValueError(f"no parameter of {path} matches the model by name and shape")
    model.load_state_dict({name: source[name] for name in loaded}, strict=False)
    return loaded


def network_predictor(spec: registry.ModelSpec, model: torch.nn.Module, batch_size: int) -> Predictor:
    """(samples, horizon) -> the network's outputs of the task's keys."""
    task = spec.task
    return lambda samples, horizon: engine.predict(model, samples, task.inputs, task.output_keys, batch_size,
                                                   horizon)


def estimator_predictor(fitted: dict[str, Any]) -> Predictor:
    """(samples, horizon) -> future crossing logits of a fitted classical model (its probabilities
    as logits; a benchmark model's one column repeated over the horizon)."""

    def predict(samples, horizon: int) -> dict[str, np.ndarray]:
        model = fitted if samples.protocol == fitted["protocol"] else dict(fitted, protocol=samples.protocol)
        prob = np.asarray(classical.probabilities(model, samples, horizon), dtype=np.float64)
        prob = prob[:, None] if prob.ndim == 1 else prob
        if prob.shape[1] == 1 and horizon > 1:
            prob = np.repeat(prob, horizon, axis=1)
        return {"future_logits": logits_from_probabilities(prob[:, :horizon])}

    return predict


@dataclass
class LoadedRun:
    """A run folder made usable: its config, model spec, horizon, predictor and the file its weights
    (and its calibration record's fingerprint) come from."""

    run_dir: Path
    config: dict[str, Any]
    spec: registry.ModelSpec
    train: Any  # the task's TrainConfig
    horizon: int
    predict: Predictor
    weights_file: Path
    epoch: int | None
    network: torch.nn.Module | None = None  # a neural run's network, in eval mode (None: a classical run)

    def fingerprint(self) -> str:
        """SHA-256 of the weights file: ties calibration.json to the model it was fitted for."""
        return sha256_file(self.weights_file)


def check_files(run_dir: Path, spec: registry.ModelSpec) -> None:
    """Refuse a run folder holding a pickle, or the weights file of the other kind of model than its config's."""
    for name in PICKLE_FILES:
        if (run_dir / name).exists():
            raise InputError(f"holds {name}, a pickle (an older stipgraph's format, which can carry code); it is "
                             "never loaded: train the run again", path=run_dir)
    foreign = ESTIMATOR_FILE if spec.neural else CHECKPOINT_FILE
    if (run_dir / foreign).exists():
        kind = "a network" if spec.neural else "a fitted estimator"
        raise InputError(f"holds {foreign}, but its {CONFIG_FILE} says {spec.name}, {kind}; the folder mixes two "
                         "runs", path=run_dir)


def load_run(checkpoint: Path, device: str = "cpu", batch_size: int = 256) -> LoadedRun:
    """Read and check a run folder (or a file inside it) and rebuild its predictor."""
    run_dir, config_path = run_paths(Path(checkpoint))
    run_config = read_run_config(config_path)
    spec = registry.get(run_config["train"]["model"])
    train = train_config(run_config, config_path)
    model_config = model_config_from(spec, run_config["model"], config_path)
    horizon = int(model_config.horizon_frames)
    check_files(run_dir, spec)
    if spec.neural:
        state, path = read_checkpoint(run_dir, run_config)
        model = load_network(spec, state, path).to(device)
        return LoadedRun(run_dir, run_config, spec, train, horizon, network_predictor(spec, model, batch_size),
                         path, int(state["epoch"]), model)
    fitted, path = load_estimator(run_dir, run_config)
    return LoadedRun(run_dir, run_config, spec, train, horizon, estimator_predictor(fitted), path, None)
