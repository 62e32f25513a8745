"""RUN/last.pt, what a killed run resumes from: one dataclass whose fields are the file's keys, so the format
is defined in one place, with the random-number states it carries and the check that a resume changes nothing
that matters."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stipgraph.errors import InputError
from stipgraph.graphmodel.settings.config import RUNTIME, TrainConfig, fields_with, inert_settings, with_new_defaults
from stipgraph.graphmodel.training import rundir

LAST_FORMAT = 1
"""The `format` key of last.pt; a file of another format is refused, never half-read."""


@dataclasses.dataclass
class ResumeState:
    """Everything the next epoch depends on, saved after every epoch: last.pt's keys, `format` aside."""

    epoch: int  # the last finished epoch
    config: dict[str, Any]  # the run's config.json
    model: dict[str, torch.Tensor]  # the network's state dict
    optimiser: dict[str, Any]
    scheduler: dict[str, Any] | None
    rng: dict[str, Any]  # `rng_state`: numpy's generator, torch's (and CUDA's) states
    history: list[dict[str, Any]]  # one metrics row per finished epoch
    best: dict[str, Any] | None  # {"epoch", "score", "val"} of the kept epoch
    epochs_since_best: int
    finished: bool
    stopped_early: bool

    def save(self, path: Path) -> Path:
        """Write last.pt atomically (`format` first, then the fields in order)."""
        record = {"format": LAST_FORMAT, **{f.name: getattr(self, f.name) for f in dataclasses.fields(self)}}
        return rundir.save_torch(record, path)

    @classmethod
    def load(cls, path: Path) -> ResumeState:
        """Read last.pt (tensors and plain values only); one InputError line for a file of another format."""
        last = rundir.load_weights(path)
        names = {f.name for f in dataclasses.fields(cls)}
        if not isinstance(last, dict) or not names | {"format"} <= set(last) or last["format"] != LAST_FORMAT:
            raise InputError(f"not a resume state of this version (format {LAST_FORMAT})", path=path)
        return cls(**{name: last[name] for name in names})

    def check_resumable(self, train_dict: dict[str, Any], identity: dict[str, Any], path: Path,
                        config_class: type = TrainConfig) -> None:
        """Refuse a resume whose settings (all but the runtime ones) or cache differ from the interrupted run's
        (a setting `config_class` gained since that run started counts at its default)."""
        stored = with_new_defaults(config_class, self.config["train"])
        ignored = set(fields_with(TrainConfig, RUNTIME)) | inert_settings(stored, train_dict)
        changed = sorted(key for key in set(stored) | set(train_dict)
                         if key not in ignored and stored.get(key) != train_dict.get(key))
        if changed:
            details = ", ".join(f"{key} {stored.get(key)!r} -> {train_dict.get(key)!r}" for key in changed)
            raise InputError(f"cannot resume with other settings ({details}); use the same options or a new --out",
                             path=path)
        if self.config["cache"] != identity:
            raise InputError("cannot resume on another cache (dataset, mode, encoder or config hash differ)", path=path)


def rng_state(rng: np.random.Generator) -> dict[str, Any]:
    """numpy's generator state and torch's (CUDA's too, where it is in use), as last.pt keeps them."""
    state = {"numpy": rng.bit_generator.state, "torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng(state: dict[str, Any]) -> np.random.Generator:
    """Put torch's states back as `rng_state` saved them; returns the numpy generator."""
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    rng = np.random.default_rng()
    rng.bit_generator.state = state["numpy"]
    return rng
