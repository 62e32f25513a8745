"""Model names -> what each model is: its task, whether it is a trained network or a fitted estimator,
its config class and how to build it. The only list of model names: `--model` help and validation,
the trainer, `eval`, `cv` and the ensembles all read it, so adding a model is one file under
`models/` and one line here.

Entries name their task, config class and builder by import path, resolved on first use, so reading
the list (the command line's help, validation) costs no torch import.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from functools import cached_property
from typing import Any

from stipgraph.errors import InputError

NEURAL, CLASSICAL = "neural", "classical"
TASKS = {"crossing": "stipgraph.graphmodel.tasks.crossing:CROSSING",
         "location": "stipgraph.graphmodel.tasks.location:LOCATION"}
"""Task name -> the object holding the task's hooks."""


def resolve(path: str) -> Any:
    """`"package.module:Name"` -> the named object."""
    module, _, name = path.partition(":")
    return getattr(importlib.import_module(module), name)


@dataclass(frozen=True)
class ModelSpec:
    """One model: a network built by `build(config)` (neural), or estimators fitted by
    `models.classical.fit` on its config (classical)."""

    name: str
    task_name: str  # a key of TASKS
    kind: str  # NEURAL | CLASSICAL
    config_path: str  # its config class (settable fields: settings.model.settable_fields)
    build_path: str | None  # neural: the network class, built from its config
    summary: str

    @property
    def neural(self) -> bool:
        return self.kind == NEURAL

    @cached_property
    def task(self) -> Any:
        return resolve(TASKS[self.task_name])

    @cached_property
    def config(self) -> type:
        return resolve(self.config_path)

    @cached_property
    def build(self) -> Any:
        return None if self.build_path is None else resolve(self.build_path)


_M = "stipgraph.graphmodel.models."
_SETTINGS = "stipgraph.graphmodel.settings.model:ModelConfig"
MODELS: dict[str, ModelSpec] = {spec.name: spec for spec in (
    ModelSpec("graph", "crossing", NEURAL, _SETTINGS, _M + "graph:GraphIntentModel",
              "the paper's pedestrian-centric graph, graph convolution + GRUs (the default)"),
    ModelSpec("concat", "crossing", NEURAL, _SETTINGS, _M + "graph:GraphIntentModel",
              "the paper's concat baseline, pooled objects beside the context node, no graph"),
    ModelSpec("gru_boxes", "crossing", NEURAL, _SETTINGS, _M + "sequence:BoxGRUModel",
              "a GRU on the pedestrian's box features"),
    ModelSpec("cnn1d", "crossing", NEURAL, _SETTINGS, _M + "sequence:TemporalCNNModel",
              "causal dilated 1D convolutions"),
    ModelSpec("constant_velocity", "crossing", CLASSICAL, _M + "classical:ClassicalConfig", None,
              "the box extrapolated at its velocity, classified by a logistic regression"),
    ModelSpec("boosted", "crossing", CLASSICAL, _M + "classical:ClassicalConfig", None,
              "gradient boosting on box motion"),
    ModelSpec("boosted_switching", "crossing", CLASSICAL, _M + "classical:SwitchingConfig", None,
              "a gradient-boosted recogniser of crossing now with start and stay experts"),
    ModelSpec("location", "location", NEURAL, _M + "location:LocationModelConfig", _M + "location:LocationGraphModel",
              "the location-centric graph, will anyone be crossing inside the car's trapezoid"),
)}
"""Every model, in the order `--help` lists them."""


def get(name: str) -> ModelSpec:
    """The spec of a model name; an unknown name is an InputError listing the known ones."""
    spec = MODELS.get(str(name))
    if spec is None:
        raise InputError(f"unknown model {name!r}; expected one of {', '.join(MODELS)}")
    return spec


def names(task: str | None = None) -> list[str]:
    """Model names, all or those of one task."""
    return [spec.name for spec in MODELS.values() if task is None or spec.task_name == task]


def help_text() -> str:
    """The `--model` help: every name and what it is."""
    return "; ".join(f"{spec.name}: {spec.summary}" for spec in MODELS.values())
