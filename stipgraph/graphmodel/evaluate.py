"""A run directory (config.json + model.pt) and a feature cache -> metrics of one split (dict, JSON)."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stipgraph.errors import InputError
from stipgraph.graphmodel.cache_reader import open_cache
from stipgraph.graphmodel.config import SPLITS, EvalConfig, ModelConfig
from stipgraph.graphmodel.metrics import benchmark_metrics, paper_metrics
from stipgraph.graphmodel.model import GraphIntentModel
from stipgraph.graphmodel.samples import INPUT_KEYS, SampleSet
from stipgraph.graphmodel.windows import PROTOCOLS, SUBSETS, Window, make_windows

CONFIG_FILE = "config.json"
CHECKPOINT_FILE = "model.pt"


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


def model_inputs(batch: dict[str, torch.Tensor], device: torch.device | str) -> dict[str, torch.Tensor]:
    """The input tensors of a batch (INPUT_KEYS only), on `device`."""
    return {key: batch[key].to(device) for key in INPUT_KEYS}


@torch.inference_mode()
def predict_probabilities(model: GraphIntentModel, samples: SampleSet, batch_size: int,
                          horizon_frames: int | None = None) -> np.ndarray:
    """Future crossing probabilities (W, K) of every window, in window order."""
    model.eval()
    device = next(model.parameters()).device
    chunks = []
    for batch in samples.batches(batch_size):
        out = model(**model_inputs(batch, device), horizon_frames=horizon_frames)
        chunks.append(torch.sigmoid(out["future_logits"]).double().cpu().numpy())
    return np.concatenate(chunks, axis=0)


def split_metrics(protocol: str, samples: SampleSet, future_prob: np.ndarray) -> dict[str, Any]:
    """Protocol metrics of (W, K) probabilities; the benchmark scores frame K of each window."""
    onset = np.array([w.onset for w in samples.windows], dtype=bool)
    if protocol == "benchmark":
        labels = np.array([w.label for w in samples.windows], dtype=np.int64)
        return benchmark_metrics(labels, future_prob[:, -1], onset=onset)
    horizon = future_prob.shape[1]
    return paper_metrics(samples.future_targets()[:, :horizon], future_prob, onset)


def _read_run(checkpoint: Path) -> tuple[dict, dict, Path, Path]:
    checkpoint = Path(checkpoint)
    run_dir = checkpoint.parent if checkpoint.is_file() else checkpoint
    config_path, model_path = run_dir / CONFIG_FILE, run_dir / CHECKPOINT_FILE
    for path in (config_path, model_path):
        if not path.is_file():
            raise InputError("missing; is this a run directory written by `stipgraph train`?", path=path)
    try:
        run_config = json.loads(config_path.read_text())
    except (OSError, ValueError) as error:
        raise InputError(f"not a readable run config ({error})", path=config_path) from None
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
    return run_config, state, config_path, model_path


def load_model(state: dict) -> GraphIntentModel:
    """Rebuild the model of a checkpoint dict and load its weights (train-split stats included)."""
    model = GraphIntentModel(ModelConfig.from_dict(state["config"]["model"]))
    model.load_state_dict(state["state_dict"])
    return model.eval()


def _write_json(path: Path, result: dict) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.name}.tmp")
    temporary.write_text(json.dumps(result, indent=2) + "\n")
    os.replace(temporary, path)


def run(cfg: EvalConfig) -> dict[str, Any]:
    """Evaluate a run's checkpoint on one split; writes `cfg.json_out` if given; returns the metrics."""
    if cfg.split not in SPLITS:
        raise InputError(f"unknown split {cfg.split!r}; expected one of {', '.join(SPLITS)}")
    run_config, state, config_path, model_path = _read_run(Path(cfg.checkpoint))
    train_cfg, model_cfg, trained_on = run_config["train"], run_config["model"], run_config["cache"]
    protocol = cfg.protocol or train_cfg["protocol"]
    subset = cfg.subset or train_cfg["subset"]
    if protocol not in PROTOCOLS:
        raise InputError(f"unknown protocol {protocol!r}; expected one of {', '.join(PROTOCOLS)}")
    if subset not in SUBSETS:
        raise InputError(f"unknown subset {subset!r}; expected one of {', '.join(SUBSETS)}")
    model_horizon = int(model_cfg["horizon_frames"])
    horizon = model_horizon if cfg.horizon_frames is None else int(cfg.horizon_frames)
    if not 1 <= horizon <= model_horizon:
        raise InputError(f"horizon {horizon} frames is outside 1..{model_horizon}, the horizon this model was "
                         "trained for", path=model_path)
    obs_frames = int(train_cfg["obs_frames"])
    stride = int(cfg.stride_frames or train_cfg["stride_frames"])
    torch.set_num_threads(max(1, cfg.num_threads))
    with open_cache(cfg.cache) as cache:
        found = cache_identity(cache)
        for key, expected in trained_on.items():
            if found.get(key) != expected:
                raise InputError(f"cache {key} is {found.get(key)!r} but the checkpoint was trained on {expected!r} "
                                 f"({config_path.name}, {model_path.name})", path=cfg.cache)
        windows = split_windows(cache, cfg.split, protocol, obs_frames, horizon, subset, stride)
        if not windows:
            raise InputError(f"no {protocol} windows (obs {obs_frames}, horizon {horizon}, subset {subset}) "
                             f"in split {cfg.split!r}", path=cfg.cache)
        samples = SampleSet(cache, windows, protocol, max_objects=cache_max_objects(cache))
    model = load_model(state).to(cfg.device)
    prob = predict_probabilities(model, samples, cfg.batch_size, horizon)
    metrics = split_metrics(protocol, samples, prob)
    result = {"protocol": protocol, "split": cfg.split, "horizon": horizon}
    result.update(metrics)
    result.update({
        "subset": subset,
        "obs_frames": obs_frames,
        "epoch": int(state["epoch"]),
        "checkpoint": str(model_path),
        "cache": str(cfg.cache),
    })
    if cfg.json_out is not None:
        _write_json(Path(cfg.json_out), result)
    return result
