"""Protocol windows and sample sets of a cache split from explicit settings, as the tests build them."""

from __future__ import annotations

from stipgraph.graphmodel.settings.config import CrossingTrainConfig
from stipgraph.graphmodel.tasks.crossing import split_windows
from stipgraph.graphmodel.tasks.crossing_samples import SampleSet


def settings(protocol: str = "paper", obs: int | None = None, horizon: int = 30, subset: str = "beh",
             stride: int = 10) -> CrossingTrainConfig:
    """A resolved crossing config of these window settings (cache and run folder unused)."""
    return CrossingTrainConfig(cache="unused.h5", out="unused", protocol=protocol, obs_frames=obs,
                               horizon_frames=horizon, subset=subset, stride_frames=stride).resolved()


def windows_of(cache, split: str, protocol: str = "paper", obs: int | None = None, horizon: int = 30,
               subset: str = "beh", stride: int = 10):
    """The protocol windows of one split of an open cache."""
    return split_windows(cache, split, settings(protocol, obs, horizon, subset, stride))


def samples_of(cache, split: str, protocol: str = "paper", obs: int | None = None, horizon: int = 30,
               subset: str = "beh", stride: int = 10, **options) -> SampleSet:
    """The protocol windows of one split of an open cache as a SampleSet."""
    return SampleSet(cache, windows_of(cache, split, protocol, obs, horizon, subset, stride), protocol, **options)


def probabilities_of(run_dir, samples, horizon: int | None = None):
    """(W, K) crossing probabilities of a trained run (neural or classical) on a sample set."""
    from stipgraph.graphmodel.scoring.calibrate import apply_temperature
    from stipgraph.graphmodel.training.rundir import load_run

    run = load_run(run_dir)
    return apply_temperature(run.predict(samples, horizon or run.horizon)["future_logits"], 1.0)


def classical_probabilities(run_dir, samples, horizon: int | None = None):
    """The raw (W, K) probabilities of a classical run's fitted estimators (no logit round trip)."""
    from pathlib import Path

    from stipgraph.graphmodel.models import classical
    from stipgraph.graphmodel.training.rundir import load_estimator, read_run_config, run_paths

    folder, config_path = run_paths(Path(run_dir))
    fitted, _ = load_estimator(folder, read_run_config(config_path))
    if samples.protocol != fitted["protocol"]:
        fitted = dict(fitted, protocol=samples.protocol)
    return classical.probabilities(fitted, samples, horizon)
