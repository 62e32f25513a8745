"""Stage-two configurations as dataclasses <-> plain dicts: the training recipe every task shares, each
task's few fields on top of it, and evaluation. A model's own switches live in `architecture`, checked
against the config class the registry gives that model."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from stipgraph.graphmodel.scoring.bootstrap import DRAWS
from stipgraph.location_protocol import DEFAULT_TRAPEZOID, trapezoid_polygon
from stipgraph.protocols import AUX_NAMES, PROTOCOLS, SUBSETS

RESIDENT_MB = 1024.0
"""Default memory budget for track arrays: a split whose tracks fit is held whole; a larger one
streams from the cache through a bounded least-recently-used store (`SampleSet`)."""
SPLITS = ("train", "val", "test")
LABELLED_SPLITS = ("train", "val")
"""The splits training may read: train for fitting, val for selection (or both for fitting)."""
LR_SCHEDULES = ("cosine", "plateau", "none")
SWITCHING_LOSSES = ("mixed", "teacher")
DEFAULT_OBS_FRAMES = {"paper": 30, "benchmark": 16, "location": 30}
"""Observed frames T when none is given, per protocol (the location task has its own protocol)."""
APPEARANCE_CHOICES = {"none": (), "orientation": ("orientation",), "all": ("orientation", "appearance")}
"""`--appearance` -> the groups of the cache's per-box appearance flags (cache.schema.APPEARANCE_GROUPS) a
crossing run reads, in this order: none (the boxes and scene alone), JAAD's body orientation, or every flag."""

RUNTIME = "runtime"
"""Role of a field that says how a run is carried out, not what it learns: a resume may change it, and a
cross-validation does not record it among the settings."""
OPTION = "option"
"""Role of a field given by a command-line option of its own (or not a setting at all), never by `--set`."""
PATH = "path"
"""Role of a filesystem path: a string in config.json, a `Path` in the config."""
FINAL_RUN = "final_run"
"""Role of a field the final run of a cross-validation (`train --from-cv`) may give beside it."""
DERIVED = "derived"
"""Role of a model config's field the run fills in from the data (dims, the registry name, the horizon)."""
SIZE = "size"
"""Role of a model config's size (units, layers, kernel frames, future steps): a positive whole number."""
ROLES = (RUNTIME, OPTION, PATH, FINAL_RUN, DERIVED, SIZE)

C = TypeVar("C")


def setting(default: Any = dataclasses.MISSING, *, roles: tuple[str, ...] = (), choices: tuple[Any, ...] = (),
            default_factory: Any = dataclasses.MISSING) -> Any:
    """A config field with its roles (`ROLES`) and, where it takes one of a few values, its `choices`:
    the one place the command line, `--set`, config.json and the checks read them from."""
    unknown = sorted(set(roles) - set(ROLES))
    if unknown:
        raise ValueError(f"unknown field roles {unknown}")
    metadata = {"roles": frozenset(roles), "choices": tuple(choices)}
    return field(default=default, default_factory=default_factory, metadata=metadata)


def fields_with(cls: type, role: str) -> tuple[str, ...]:
    """The names of the fields of config class `cls` that have `role`, in field order."""
    return tuple(f.name for f in dataclasses.fields(cls) if role in f.metadata.get("roles", ()))


def choices_of(cls: type, name: str) -> tuple[Any, ...]:
    """The values field `name` of `cls` may take (empty: any of its type)."""
    return next(f.metadata.get("choices", ()) for f in dataclasses.fields(cls) if f.name == name)


def field_default(found: dataclasses.Field) -> Any:
    """A dataclass field's default, its factory's value, or None where it has neither."""
    if found.default is not dataclasses.MISSING:
        return found.default
    return None if found.default_factory is dataclasses.MISSING else found.default_factory()


def default_of(cls: type, name: str) -> Any:
    """The default of field `name` of `cls` (None where it has none)."""
    return field_default(next(f for f in dataclasses.fields(cls) if f.name == name))


def check_choices(config: Any) -> None:
    """ValueError naming the first field of `config` whose value is not one of its `choices`."""
    for f in dataclasses.fields(config):
        if f.metadata.get("choices"):
            check_choice(f.name, getattr(config, f.name), f.metadata["choices"])


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """A config dataclass as JSON-able values: paths as strings, tuples as lists."""
    out = {}
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if isinstance(value, Path):
            value = str(value)
        elif isinstance(value, tuple):
            value = list(value)
        out[f.name] = value
    return out


def with_new_defaults(cls: type, stored: dict[str, Any]) -> dict[str, Any]:
    """Settings a run or cv recorded (`config_to_dict`), with the fields of `cls` it lacks at their defaults: a
    record written before a setting existed ran as its default does, so resuming it is not a change."""
    missing = {}
    for f in dataclasses.fields(cls):
        if f.name not in stored:
            value = default_of(cls, f.name)
            missing[f.name] = str(value) if isinstance(value, Path) else list(value) if isinstance(value, tuple) \
                else value
    return {**missing, **stored}


def inert_settings(stored: dict[str, Any], given: dict[str, Any]) -> set[str]:
    """Settings that change nothing in either of two recorded runs, so a resume need not match them: the
    appearance dropout of runs that read no appearance (its default moved from 0.3 to 0.5)."""
    if stored.get("appearance", "none") == "none" and given.get("appearance", "none") == "none":
        return {"appearance_dropout"}
    return set()


def config_from_dict(cls: type[C], data: dict[str, Any]) -> C:
    """The inverse of `config_to_dict`; an unknown field is a ValueError naming it."""
    names = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ValueError(f"unknown {cls.__name__} fields: {', '.join(unknown)}")
    kwargs = {}
    for name, value in data.items():
        if PATH in names[name].metadata.get("roles", ()) and value is not None:
            value = Path(value)
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[name] = value
    return cls(**kwargs)


def check_choice(name: str, value: Any, choices: tuple) -> None:
    """ValueError unless `value` is one of `choices`."""
    if value not in choices:
        raise ValueError(f"{name} must be one of {choices}, not {value!r}")


def check_positive(name: str, value: Any) -> None:
    """ValueError naming `name` unless `value` is a whole number >= 1 (a size, a count of epochs or threads)."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive whole number, not {value!r}")


def check_device(device: Any) -> None:
    """ValueError unless `device` is cpu, or cuda / cuda:N with that GPU present, so a run fails before it writes."""
    import torch

    try:
        parsed = torch.device(device) if isinstance(device, str) else None
    except (RuntimeError, TypeError, ValueError):
        parsed = None
    if parsed is None or parsed.type not in ("cpu", "cuda"):
        raise ValueError(f"device must be cpu, cuda or cuda:N, not {device!r}")
    if parsed.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device}: CUDA is not available here (no usable GPU or driver); use device=cpu")
    if parsed.type == "cuda" and parsed.index is not None and parsed.index >= torch.cuda.device_count():
        raise ValueError(f"device {device}: this machine has {torch.cuda.device_count()} GPU(s), "
                         f"cuda:0..cuda:{torch.cuda.device_count() - 1}")


def split_names(splits: Any) -> tuple[str, ...]:
    """Split names as a tuple of strings: comma-separated text ("train,val") is split at its commas, not into
    characters."""
    if isinstance(splits, str):
        return tuple(part.strip() for part in splits.split(","))
    return tuple(str(name) for name in splits)


def _relative_weights(aux_weights: Any, names: tuple[str, ...]) -> dict[str, Any]:
    """`aux_weights` as a dict (None: empty); ValueError saying what the setting expects when it is none."""
    if aux_weights is None:
        return {}
    if not isinstance(aux_weights, dict):
        raise ValueError(f"aux_weights must be a JSON object of relative weights by auxiliary name, e.g. "
                         f"{{\"{names[0]}\": 2}} (names: {', '.join(names)}), not {aux_weights!r}")
    return dict(aux_weights)


def aux_loss_weights(aux_weight: float, aux_weights: dict[str, float] | None,
                     names: tuple[str, ...] = AUX_NAMES) -> tuple[float, ...]:
    """Per-name weights of the auxiliary losses, aligned with `names`, summing to `aux_weight`.

    `aux_weights` holds relative weights by name (a missing name counts 1, None means all
    equal); the total stays `aux_weight`, so that stays the one knob of the auxiliary terms.
    """
    relative = _relative_weights(aux_weights, names)
    unknown = sorted(set(relative) - set(names))
    if unknown:
        raise ValueError(f"aux_weights: unknown auxiliary names {unknown}; expected some of {list(names)}")
    values = [relative.get(name, 1.0) for name in names]
    if any(isinstance(v, bool) or not isinstance(v, (int, float)) or not v >= 0 for v in values):
        raise ValueError(f"aux_weights must give each name a number >= 0, not {relative}")
    values = [float(v) for v in values]
    total = sum(values)
    return tuple(0.0 for _ in values) if total == 0 else tuple(aux_weight * v / total for v in values)


@dataclass
class TrainConfig:
    """`stipgraph train`: a cache, a run directory and the training recipe every task shares.

    `model` names a registry entry; `architecture` holds that model's own switches (fields of
    its config class, e.g. graph_layers). `train_splits` are the labelled splits fitted on: with
    "train" alone the epoch is selected on val (early stopping, calibration on val); with
    "train" and "val" there is nothing to select on, so every epoch runs and the last is kept.
    """

    cache: Path = setting(roles=(RUNTIME, OPTION, PATH, FINAL_RUN))
    out: Path = setting(roles=(RUNTIME, OPTION, PATH, FINAL_RUN))
    model: str = setting("graph", roles=(OPTION,))
    obs_frames: int | None = None  # None: the protocol's default (DEFAULT_OBS_FRAMES)
    horizon_frames: int = 30  # K future frames (the benchmark protocol predicts one label: K = 1)
    stride_frames: int = 10  # between window starts
    train_stride_frames: int | None = None  # the training windows' stride alone (None: stride_frames); denser data
    seed: int = setting(0, roles=(FINAL_RUN,))
    epochs: int = 15
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 1e-4
    grad_clip: float = 5.0
    patience: int = 5  # early stopping: epochs without a better val score (0: never stop early)
    lr_schedule: str = setting("cosine", choices=LR_SCHEDULES)  # cosine | plateau | none
    min_lr: float = 0.0
    init: Path | None = setting(None, roles=(PATH,))  # a trained run directory (or model.pt) to start from: `rundir.initialise_from`
    architecture: dict[str, Any] = setting(default_factory=dict, roles=(OPTION,))  # the model's own switches
    train_splits: tuple[str, ...] = ("train",)  # fitted on; ("train", "val"): no val selection
    videos: tuple[str, ...] | None = None  # only these videos of the splits (a cross-validation fold); None: all
    from_cv: Path | None = setting(None, roles=(PATH,))  # a `stipgraph cv` JSON: its temperature calibrates a run trained on train and val
    resume: bool = setting(False, roles=(RUNTIME, OPTION, FINAL_RUN))  # continue RUN/last.pt
    resident_mb: float = RESIDENT_MB  # hold a split's tracks when they fit, else stream them
    device: str = setting("cpu", roles=(RUNTIME,))
    num_threads: int = setting(2, roles=(RUNTIME,))
    progress: bool = setting(True, roles=(RUNTIME, OPTION))

    @property
    def protocol_name(self) -> str:
        """The protocol windows are cut by (the location task has its own)."""
        return "location"

    @property
    def selects_on_val(self) -> bool:
        """Whether val is held out for epoch selection, early stopping and calibration."""
        return "val" not in self.train_splits

    def resolved(self) -> TrainConfig:
        """A validated copy with defaults filled in (obs_frames); ValueError names what is wrong."""
        obs = DEFAULT_OBS_FRAMES[self.protocol_name] if self.obs_frames is None else self.obs_frames
        for name, value in (("obs_frames", obs), ("horizon_frames", self.horizon_frames),
                            ("stride_frames", self.stride_frames), ("epochs", self.epochs),
                            ("train_stride_frames", self.stride_frames if self.train_stride_frames is None
                             else self.train_stride_frames),
                            ("batch_size", self.batch_size), ("num_threads", self.num_threads)):
            check_positive(name, value)
        grad_clip = self.grad_clip
        if isinstance(grad_clip, bool) or not isinstance(grad_clip, (int, float)) or not grad_clip >= 0:
            raise ValueError(f"grad_clip must be a number >= 0 (0: no clipping), not {grad_clip!r}")
        check_device(self.device)
        patience = self.patience
        if isinstance(patience, bool) or not isinstance(patience, int) or patience < 0:
            raise ValueError(f"patience must be a whole number of epochs >= 0 (0: no early stopping), not {patience!r}")
        check_choices(self)
        if not float(self.lr) > 0 or not math.isfinite(float(self.lr)):
            raise ValueError(f"lr must be a positive number, not {self.lr!r}")
        if not 0.0 <= float(self.min_lr) <= float(self.lr):
            raise ValueError(f"min_lr must be in 0..lr ({self.lr}), not {self.min_lr!r}")
        if self.resident_mb < 0:
            raise ValueError(f"resident_mb must be >= 0 (0: no limit), not {self.resident_mb}")
        splits = split_names(self.train_splits)
        if not splits or len(set(splits)) != len(splits) or not set(splits) <= set(LABELLED_SPLITS) \
                or "train" not in splits:
            raise ValueError(f"train_splits must be train or train,val, not {','.join(map(str, splits))!r}")
        videos = None if self.videos is None else tuple(sorted(set(map(str, self.videos))))
        if videos is not None and not videos:
            raise ValueError("videos, when given, must name at least one video")
        return dataclasses.replace(self, obs_frames=obs, cache=Path(self.cache), out=Path(self.out),
                                   init=None if self.init is None else Path(self.init),
                                   from_cv=None if self.from_cv is None else Path(self.from_cv),
                                   architecture=dict(self.architecture), train_splits=splits, videos=videos)

    def to_dict(self) -> dict[str, Any]:
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        return config_from_dict(cls, data)


@dataclass
class CrossingTrainConfig(TrainConfig):
    """Training of the crossing task: the shared recipe plus the protocol and the loss weights."""

    protocol: str = setting("paper", choices=PROTOCOLS)
    subset: str = setting("beh", choices=SUBSETS)  # benchmark sample set: behaviour tracks, or with bystanders
    aux_weight: float = 0.2  # total weight of the auxiliary behaviour losses
    aux_weights: dict[str, float] | None = None  # relative weight per AUX_NAMES name; see aux_loss_weights
    observed_weight: float = 0.5  # weight of the observed-frame crossing loss
    onset_weight: float = 1.0  # future loss weight of onset windows (not crossing at the last observed frame)
    switching_loss: str = setting("mixed", choices=SWITCHING_LOSSES)  # future_head switching: mixed (BCE of the mixture) | teacher (per branch)
    appearance: str = setting("none", choices=tuple(APPEARANCE_CHOICES))  # per-box flags the pedestrian node reads (APPEARANCE_CHOICES)
    appearance_dropout: float = 0.5  # training: chance that a window's appearance groups are all hidden (unknown)

    @property
    def protocol_name(self) -> str:
        return self.protocol

    @property
    def appearance_groups(self) -> tuple[str, ...]:
        """The cache's appearance groups the run reads (empty for `appearance` none)."""
        return APPEARANCE_CHOICES[self.appearance]

    def resolved(self) -> CrossingTrainConfig:
        """Protocol defaults too: the benchmark predicts one label (horizon 1)."""
        check_choices(self)
        dropout = self.appearance_dropout
        if isinstance(dropout, bool) or not isinstance(dropout, (int, float)) or not 0.0 <= dropout < 1.0:
            raise ValueError(f"appearance_dropout must be a probability in [0, 1), not {dropout!r}")
        if not self.onset_weight > 0:
            raise ValueError(f"onset_weight must be positive, not {self.onset_weight}")
        aux_loss_weights(self.aux_weight, self.aux_weights)
        resolved = super().resolved()
        return dataclasses.replace(resolved, horizon_frames=1 if self.protocol == "benchmark" else self.horizon_frames)


@dataclass
class LocationTrainConfig(TrainConfig):
    """Training of the location task: the shared recipe plus the trapezoid, the node count and the loss."""

    trapezoid: tuple[float, ...] = DEFAULT_TRAPEZOID  # x1, y1, ..., x4, y4 normalised
    max_nodes: int = 10  # N peripheral nodes per frame, nearest the trapezoid
    frame_weight: float = 0.5  # weight of the per-future-frame loss beside the cumulative (within 1..k) loss
    balanced: bool = False  # class-balance both losses (pos_weight = negatives / positives)

    def resolved(self) -> LocationTrainConfig:
        """The trapezoid as 8 floats of a valid convex quadrilateral too."""
        if isinstance(self.max_nodes, bool) or not isinstance(self.max_nodes, int) or self.max_nodes < 1:
            raise ValueError(f"max_nodes must be a positive whole number, not {self.max_nodes!r}")
        trapezoid = tuple(float(v) for v in trapezoid_polygon(self.trapezoid).ravel())
        return dataclasses.replace(super().resolved(), trapezoid=trapezoid)


@dataclass
class CVConfig:
    """`stipgraph cv`: the training config of every fold, the folds, and where results go."""

    train: TrainConfig  # the model and its settings; its train_splits and videos are the cv's to set
    json_out: Path
    out: Path | None = None  # the fold runs; None: beside json_out, `<stem>.folds/`
    folds: int = 5
    repeats: int = 1
    fold_seed: int = 0  # repeat r shuffles with fold_seed + r
    bootstrap: int = DRAWS
    hide_appearance: bool = False  # also score the folds with the appearance flags hidden (`hidden` in the JSON)
    progress: bool = True

    @property
    def folder(self) -> Path:
        return Path(self.out) if self.out is not None else Path(self.json_out).with_suffix(".folds")


@dataclass
class EvalConfig:
    """`stipgraph eval`: a cache, a run directory, a split; None fields come from the run."""

    cache: Path = setting(roles=(PATH,))
    checkpoint: Path = setting(roles=(PATH,))  # the run directory (config.json + model.pt or model.skops), or a file inside it
    split: str = setting("val", choices=SPLITS)
    horizon_frames: int | None = None  # None: the model's horizon
    protocol: str | None = setting(None, choices=(None, *PROTOCOLS))  # None: the run's (crossing task)
    subset: str | None = setting(None, choices=(None, *SUBSETS))  # None: the run's (crossing task)
    stride_frames: int | None = None  # None: the run's
    json_out: Path | None = setting(None, roles=(PATH,))
    reliability_out: Path | None = setting(None, roles=(PATH,))  # reliability diagram PNG, before/after calibration
    resident_mb: float = RESIDENT_MB  # see TrainConfig
    bootstrap: int = 1000  # draws of the video-bootstrap 95% intervals (0: none)
    hide_appearance: bool = False  # score with the run's appearance groups hidden (every box unknown)
    batch_size: int = 256
    device: str = "cpu"
    num_threads: int = 2

    def to_dict(self) -> dict[str, Any]:
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> EvalConfig:
        return config_from_dict(cls, data)
