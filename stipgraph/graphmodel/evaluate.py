"""A run directory (config.json + model.pt, calibration.json) and a feature cache -> metrics of one split
(dict, JSON), before and after temperature scaling, and optionally a reliability diagram (PNG).

The temperature comes from the run's calibration.json, fitted on the val split when training
ended; a run without one (or whose model.pt changed since) is calibrated on val here and the
record written into the run. The temperature is never fitted on the split being scored unless
that split is val.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import importlib.util
import json
import os
import tempfile
from pathlib import Path
from types import ModuleType
from typing import Any, Callable

import numpy as np
import torch

from stipgraph.errors import InputError
from stipgraph.graphmodel import model as model_module
from stipgraph.graphmodel.cache_reader import open_cache
from stipgraph.graphmodel.calibrate import (
    CALIBRATION_FILE,
    RELIABILITY_BINS,
    apply_temperature,
    calibration_record,
    logits_from_probabilities,
    read_calibration,
    reliability_bins,
)
from stipgraph.graphmodel.config import SPLITS, EvalConfig, ModelConfig
from stipgraph.graphmodel.metrics import benchmark_metrics, expected_calibration_error, paper_metrics
from stipgraph.graphmodel.samples import INPUT_KEYS, SampleSet
from stipgraph.graphmodel.windows import PROTOCOLS, SUBSETS, Window, make_windows

CONFIG_FILE = "config.json"
CHECKPOINT_FILE = "model.pt"
BASELINES_MODULE = "stipgraph.graphmodel.baselines"

Predictor = Callable[[SampleSet, int], np.ndarray]
"""(samples, horizon) -> future crossing logits (W, horizon)."""


def _fsync_directory(folder: Path) -> None:
    try:
        descriptor = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(descriptor)
    except OSError:
        pass
    finally:
        os.close(descriptor)


def write_atomic(path: Path, write: Callable[[Any], None]) -> Path:
    """Call `write(handle)` on a temp file beside `path`, fsync it, rename it over `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    descriptor, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(descriptor, "wb") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    _fsync_directory(path.parent)
    return path


def write_bytes_atomic(path: Path, data: bytes) -> Path:
    """Write `data` to `path` atomically (temp file in the same folder, fsync, os.replace)."""
    return write_atomic(path, lambda handle: handle.write(data))


def write_json_atomic(path: Path, data: Any) -> Path:
    """Write `data` as indented JSON to `path` atomically."""
    return write_bytes_atomic(path, (json.dumps(data, indent=2) + "\n").encode())


def save_torch_atomic(obj: Any, path: Path) -> Path:
    """torch.save `obj` to `path` atomically."""
    return write_atomic(path, lambda handle: torch.save(obj, handle))


def file_digest(path: Path) -> str:
    """sha256 of a file's bytes (ties calibration.json to the model.pt it was fitted for)."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def classical_module() -> ModuleType | None:
    """stipgraph.graphmodel.baselines when it exists (classical baselines), else None."""
    if importlib.util.find_spec(BASELINES_MODULE) is None:
        return None
    return importlib.import_module(BASELINES_MODULE)


def is_classical(model_name: str) -> bool:
    """Whether `model_name` names a classical baseline of stipgraph.graphmodel.baselines."""
    baselines = classical_module()
    return baselines is not None and model_name in getattr(baselines, "CLASSICAL_MODELS", ())


def cache_identity(cache) -> dict[str, Any]:
    """What a checkpoint must share with a cache: dataset, mode, encoder, config hash, feature dims."""
    attrs = cache.attrs
    return {
        "dataset": str(attrs.get("dataset")),
        "mode": str(attrs.get("mode")),
        "encoder": str(attrs.get("encoder")),
        "config_hash": str(attrs.get("config_hash")),
        "pedestrian_dim": int(cache.pedestrian_dim),
        "context_dim": int(cache.context_dim),
        "object_dim": int(cache.object_dim),
    }


def cache_max_objects(cache) -> int | None:
    """N, the most objects per frame the cache was extracted with (None if it does not say)."""
    value = (cache.attrs.get("config_json") or {}).get("max_objects")
    return None if value is None else int(value)


def split_windows(cache, split: str, protocol: str, obs_frames: int, horizon_frames: int, subset: str,
                  stride_frames: int) -> list[Window]:
    """Protocol windows over the tracks of one split of the cache index."""
    tracks = cache.track_targets(split=split)
    return make_windows(tracks, protocol, obs_frames, horizon_frames, subset=subset, stride_frames=stride_frames)


def split_sample_set(cache, split: str, protocol: str, obs_frames: int, horizon_frames: int, subset: str,
                     stride_frames: int, resident_mb: float | None, path: Path) -> SampleSet:
    """The protocol windows of one split as a SampleSet; no window at all is an InputError naming `path`."""
    windows = split_windows(cache, split, protocol, obs_frames, horizon_frames, subset, stride_frames)
    if not windows:
        raise InputError(f"no {protocol} windows (obs {obs_frames}, horizon {horizon_frames}, subset {subset}) "
                         f"in split {split!r}", path=path)
    return SampleSet(cache, windows, protocol, max_objects=cache_max_objects(cache), resident_mb=resident_mb)


def model_inputs(batch: dict[str, torch.Tensor], device: torch.device | str) -> dict[str, torch.Tensor]:
    """The input tensors of a batch (INPUT_KEYS only), on `device`."""
    return {key: batch[key].to(device) for key in INPUT_KEYS}


@torch.inference_mode()
def predict_logits(model: torch.nn.Module, samples: SampleSet, batch_size: int,
                   horizon_frames: int | None = None) -> np.ndarray:
    """Future crossing logits (W, K) float64 of every window, in window order."""
    model.eval()
    device = next(model.parameters()).device
    chunks = []
    for batch in samples.batches(batch_size):
        out = model(**model_inputs(batch, device), horizon_frames=horizon_frames)
        chunks.append(out["future_logits"].double().cpu().numpy())
    return np.concatenate(chunks, axis=0)


def predict_probabilities(model: torch.nn.Module, samples: SampleSet, batch_size: int,
                          horizon_frames: int | None = None) -> np.ndarray:
    """Future crossing probabilities (W, K) of every window, in window order."""
    return apply_temperature(predict_logits(model, samples, batch_size, horizon_frames), 1.0)


def scored_columns(protocol: str, values: np.ndarray) -> np.ndarray:
    """The (W, K) columns a protocol scores: all K (paper) or frame K alone, (W,) (benchmark)."""
    return values[:, -1] if protocol == "benchmark" else values


def split_targets(protocol: str, samples: SampleSet, horizon: int) -> np.ndarray:
    """Ground truth matching `scored_columns`: (W, horizon) future labels, or (W,) window labels."""
    if protocol == "benchmark":
        return np.array([w.label for w in samples.windows], dtype=np.int64)
    return samples.future_targets()[:, :horizon]


def split_metrics(protocol: str, samples: SampleSet, future_prob: np.ndarray) -> dict[str, Any]:
    """Protocol metrics of (W, K) probabilities; the benchmark scores frame K of each window."""
    onset = np.array([w.onset for w in samples.windows], dtype=bool)
    if protocol == "benchmark":
        labels = np.array([w.label for w in samples.windows], dtype=np.int64)
        return benchmark_metrics(labels, future_prob[:, -1], onset=onset)
    horizon = future_prob.shape[1]
    return paper_metrics(samples.future_targets()[:, :horizon], future_prob, onset)


def model_config_from(data: Any, path: Path) -> ModelConfig:
    """The ModelConfig of a checkpoint; unknown fields, missing required ones or bad values are one error."""
    if not isinstance(data, dict):
        raise InputError("checkpoint model config is not a mapping", path=path)
    fields = dataclasses.fields(ModelConfig)
    known = {f.name for f in fields}
    required = {f.name for f in fields if f.default is dataclasses.MISSING
                and f.default_factory is dataclasses.MISSING}
    unknown = sorted(set(data) - known)
    if unknown:
        raise InputError(f"checkpoint model config has fields this version of stipgraph does not know: "
                         f"{', '.join(unknown)} (a newer version, or a model switch this code lacks)", path=path)
    missing = sorted(required - set(data))
    if missing:
        raise InputError(f"checkpoint model config lacks required fields: {', '.join(missing)}", path=path)
    try:
        return ModelConfig.from_dict(data)
    except (TypeError, ValueError) as error:
        raise InputError(f"bad checkpoint model config ({error})", path=path) from None


def build_model(model_cfg: ModelConfig) -> torch.nn.Module:
    """The model of a config: model.build_model where it exists, else GraphIntentModel."""
    factory = getattr(model_module, "build_model", None)
    return factory(model_cfg) if factory is not None else model_module.GraphIntentModel(model_cfg)


def load_model(state: dict, path: Path | None = None) -> torch.nn.Module:
    """Rebuild the model of a checkpoint dict and load its weights (train-split stats included)."""
    where = path if path is not None else CHECKPOINT_FILE
    model = build_model(model_config_from(state["config"]["model"], Path(where)))
    try:
        model.load_state_dict(state["state_dict"])
    except (RuntimeError, KeyError, ValueError) as error:
        first = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise InputError(f"weights do not fit the checkpoint's model config ({first})", path=where) from None
    return model.eval()


def run_paths(checkpoint: Path) -> tuple[Path, Path]:
    """(run directory, its config.json) of a run directory or of a file inside one."""
    checkpoint = Path(checkpoint)
    run_dir = checkpoint.parent if checkpoint.is_file() else checkpoint
    return run_dir, run_dir / CONFIG_FILE


def read_run_config(config_path: Path) -> dict[str, Any]:
    """config.json of a run, with its `train` section."""
    if not config_path.is_file():
        raise InputError("missing; is this a run directory written by `stipgraph train`?", path=config_path)
    try:
        run_config = json.loads(config_path.read_text())
    except (OSError, ValueError) as error:
        raise InputError(f"not a readable run config ({error})", path=config_path) from None
    if not isinstance(run_config, dict) or not isinstance(run_config.get("train"), dict):
        raise InputError("run config lacks 'train'", path=config_path)
    return run_config


def read_checkpoint(run_dir: Path, run_config: dict[str, Any]) -> tuple[dict, Path]:
    """model.pt of a run (weights_only), checked against config.json."""
    config_path, model_path = run_dir / CONFIG_FILE, run_dir / CHECKPOINT_FILE
    if not model_path.is_file():
        raise InputError("missing; is this a run directory written by `stipgraph train`?", path=model_path)
    try:
        state = torch.load(model_path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises many types for a corrupt or foreign file
        raise InputError(f"not a readable checkpoint ({type(error).__name__}: {error})", path=model_path) from None
    if (not isinstance(state, dict) or not {"state_dict", "config", "epoch"} <= set(state)
            or not isinstance(state["config"], dict)):
        raise InputError("checkpoint lacks state_dict/config/epoch", path=model_path)
    for key in ("train", "model", "cache"):
        if key not in run_config:
            raise InputError(f"run config lacks {key!r}", path=config_path)
        if state["config"].get(key) != run_config[key]:
            raise InputError(f"{CONFIG_FILE} and {CHECKPOINT_FILE} disagree on {key!r}; one of them was replaced",
                             path=run_dir)
    return state, model_path


def _read_run(checkpoint: Path) -> tuple[dict, dict, Path, Path]:
    """(run config, checkpoint dict, config.json, model.pt) of a run directory or a file inside one."""
    run_dir, config_path = run_paths(Path(checkpoint))
    run_config = read_run_config(config_path)
    state, model_path = read_checkpoint(run_dir, run_config)
    return run_config, state, config_path, model_path


def fit_run_calibration(predict: Predictor, samples: SampleSet, protocol: str, subset: str, horizon: int,
                        fingerprint_path: Path, logits: np.ndarray | None = None) -> dict[str, Any]:
    """Temperature-scaling record of a run fitted on its val `samples` (logits computed unless given)."""
    logits = predict(samples, horizon) if logits is None else logits
    labels = split_targets(protocol, samples, horizon)
    return calibration_record(scored_columns(protocol, logits), labels, protocol=protocol, subset=subset,
                              horizon=horizon, windows=len(samples), fingerprint=file_digest(fingerprint_path),
                              fingerprint_file=fingerprint_path.name)


def _current_calibration(run_dir: Path, fingerprint_path: Path) -> dict[str, Any] | None:
    record = read_calibration(run_dir / CALIBRATION_FILE)
    if record is None or record.get("fingerprint") != file_digest(fingerprint_path):
        return None
    return record


def _graph_predictor(model: torch.nn.Module, batch_size: int) -> Predictor:
    return lambda samples, horizon: predict_logits(model, samples, batch_size, horizon)


def _classical_predictor(run_dir: Path) -> Predictor:
    baselines = classical_module()

    def predict(samples: SampleSet, horizon: int) -> np.ndarray:
        prob = np.asarray(baselines.predict_classical(run_dir, samples, horizon), dtype=np.float64)
        prob = prob[:, None] if prob.ndim == 1 else prob
        if prob.shape[1] < horizon:
            prob = np.repeat(prob[:, -1:], horizon, axis=1) if prob.shape[1] == 1 else prob
        if prob.shape[0] != len(samples) or prob.shape[1] < horizon:
            raise InputError(f"classical predictions have shape {prob.shape}, expected ({len(samples)}, {horizon})",
                             path=run_dir)
        return logits_from_probabilities(prob[:, :horizon])

    return predict


def load_predictor(run_dir: Path, config_path: Path, run_config: dict[str, Any], device: str,
                   batch_size: int) -> tuple[Predictor, dict | None, Path, Path, int]:
    """A run's predictor (samples, horizon) -> (W, K) logits, its checkpoint dict (None for a
    classical run), the file it was read from, the file its calibration is keyed to, and its horizon."""
    train_cfg = run_config["train"]
    if is_classical(str(train_cfg.get("model"))):
        fingerprint = run_dir / getattr(classical_module(), "ESTIMATOR_FILE", CONFIG_FILE)
        if not fingerprint.is_file():
            raise InputError("missing; is this a classical run directory written by `stipgraph train`?",
                             path=fingerprint)
        horizon = int((run_config.get("model") or {}).get("horizon_frames", train_cfg["horizon_frames"]))
        return _classical_predictor(run_dir), None, config_path, fingerprint, horizon
    state, model_path = read_checkpoint(run_dir, run_config)
    predict = _graph_predictor(load_model(state, model_path).to(device), batch_size)
    horizon = int(model_config_from(run_config["model"], config_path).horizon_frames)
    return predict, state, model_path, model_path, horizon


def _with_calibration(result: dict[str, Any], protocol: str, samples: SampleSet, logits: np.ndarray,
                      temperature: float | None) -> None:
    labels = split_targets(protocol, samples, logits.shape[1])
    scores = scored_columns(protocol, logits)
    before = apply_temperature(scores, 1.0)
    after = None if temperature is None else apply_temperature(scores, temperature)
    result["temperature"] = temperature
    result["ece_calibrated"] = None if after is None else expected_calibration_error(labels, after)
    onset = result.get("onset")
    if isinstance(onset, dict):
        flags = np.array([w.onset for w in samples.windows], dtype=bool)
        onset["ece_calibrated"] = (None if after is None or not flags.any()
                                   else expected_calibration_error(labels[flags], after[flags]))
    result["reliability"] = {
        "n_bins": RELIABILITY_BINS,
        "before": reliability_bins(labels, before),
        "after": None if after is None else reliability_bins(labels, after),
    }


def run(cfg: EvalConfig) -> dict[str, Any]:
    """Evaluate a run's checkpoint on one split; writes `cfg.json_out` (and `reliability_out`) if given."""
    if cfg.split not in SPLITS:
        raise InputError(f"unknown split {cfg.split!r}; expected one of {', '.join(SPLITS)}")
    run_dir, config_path = run_paths(Path(cfg.checkpoint))
    run_config = read_run_config(config_path)
    train_cfg = run_config["train"]
    predict, state, model_path, fingerprint, model_horizon = load_predictor(run_dir, config_path, run_config,
                                                                            cfg.device, cfg.batch_size)
    trained_on = run_config.get("cache") or {}
    protocol = cfg.protocol or train_cfg["protocol"]
    subset = cfg.subset or train_cfg["subset"]
    if protocol not in PROTOCOLS:
        raise InputError(f"unknown protocol {protocol!r}; expected one of {', '.join(PROTOCOLS)}")
    if subset not in SUBSETS:
        raise InputError(f"unknown subset {subset!r}; expected one of {', '.join(SUBSETS)}")
    horizon = model_horizon if cfg.horizon_frames is None else int(cfg.horizon_frames)
    if not 1 <= horizon <= model_horizon:
        raise InputError(f"horizon {horizon} frames is outside 1..{model_horizon}, the horizon this model was "
                         "trained for", path=model_path)
    obs_frames = int(train_cfg["obs_frames"])
    run_stride = int(train_cfg["stride_frames"])
    stride = int(cfg.stride_frames or run_stride)
    run_protocol, run_subset = train_cfg["protocol"], train_cfg["subset"]
    torch.set_num_threads(max(1, cfg.num_threads))
    with open_cache(cfg.cache) as cache:
        found = cache_identity(cache)
        for key, expected in trained_on.items():
            if found.get(key) != expected:
                raise InputError(f"cache {key} is {found.get(key)!r} but the checkpoint was trained on {expected!r} "
                                 f"({config_path.name}, {model_path.name})", path=cfg.cache)
        fps = float(cache.fps)
        samples = split_sample_set(cache, cfg.split, protocol, obs_frames, horizon, subset, stride, cfg.resident_mb,
                                   cfg.cache)
        logits = predict(samples, horizon)
        calibration = _current_calibration(run_dir, fingerprint)
        if calibration is None:
            same_as_val = (cfg.split, protocol, subset, horizon, stride) == (
                "val", run_protocol, run_subset, model_horizon, run_stride)
            if same_as_val:
                calibration = fit_run_calibration(predict, samples, protocol, subset, horizon, fingerprint, logits)
            else:
                val_windows = split_windows(cache, "val", run_protocol, obs_frames, model_horizon, run_subset,
                                            run_stride)
                if val_windows:
                    val_set = SampleSet(cache, val_windows, run_protocol, max_objects=cache_max_objects(cache),
                                        resident_mb=cfg.resident_mb)
                    calibration = fit_run_calibration(predict, val_set, run_protocol, run_subset, model_horizon,
                                                      fingerprint)
            if calibration is not None:
                write_json_atomic(run_dir / CALIBRATION_FILE, calibration)
    metrics = split_metrics(protocol, samples, apply_temperature(logits, 1.0))
    result = {"protocol": protocol, "split": cfg.split, "horizon": horizon}
    result.update(metrics)
    _with_calibration(result, protocol, samples, logits, None if calibration is None else calibration["temperature"])
    result.update({
        "subset": subset,
        "obs_frames": obs_frames,
        "fps": fps,
        "epoch": None if state is None else int(state["epoch"]),
        "checkpoint": str(model_path),
        "cache": str(cfg.cache),
        "calibration": None if calibration is None else {
            "file": str(run_dir / CALIBRATION_FILE),
            **{k: calibration.get(k) for k in ("fitted_on", "protocol", "subset", "horizon", "samples")},
        },
    })
    if cfg.json_out is not None:
        write_json_atomic(Path(cfg.json_out), result)
    reliability_out = getattr(cfg, "reliability_out", None)
    if reliability_out is not None:
        from stipgraph.graphmodel.report import reliability_diagram

        title = f"{cfg.split} split, {protocol} protocol, horizon {horizon}"
        reliability_diagram(result, Path(reliability_out), title=title)
    return result
