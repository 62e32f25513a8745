"""Flat option values (the command line's, `--set NAME=VALUE` items, keyword arguments) -> the training
config of the model's task, each name routed to a training field or to the model's own `architecture`,
and refused with one line when the model has no such setting."""

from __future__ import annotations

import dataclasses
import difflib
import json
from pathlib import Path
from typing import Any, Sequence

from stipgraph.errors import InputError
from stipgraph.graphmodel.scoring.calibrate import check_calibration
from stipgraph.graphmodel.settings import registry
from stipgraph.graphmodel.settings.config import OPTION, TrainConfig, field_default, fields_with
from stipgraph.graphmodel.settings.model import settable_fields
from stipgraph.graphmodel.settings.recipes import applicable, recipe_settings
from stipgraph.location_protocol import parse_trapezoid

def _fields(spec: registry.ModelSpec) -> tuple[dict[str, dataclasses.Field], dict[str, dataclasses.Field]]:
    """(training fields of the model's task config, the model's settable architecture fields), by name."""
    training = {f.name: f for f in dataclasses.fields(spec.task.config_class)}
    settable = set(settable_fields(spec.config))
    architecture = {f.name: f for f in dataclasses.fields(spec.config) if f.name in settable}
    return training, architecture


def _annotation(field: dataclasses.Field) -> str:
    """A field's type as written (a string under `from __future__ import annotations`), e.g. "Path | None"."""
    return field.type if isinstance(field.type, str) else getattr(field.type, "__name__", str(field.type))


def _parse_tuple(text: str, element: type) -> tuple:
    """Comma-separated text (or a JSON list) -> a tuple of `element`s: "train,val" is ("train", "val"), never
    its characters."""
    if text.strip().startswith("["):
        value = json.loads(text)
        if not isinstance(value, list):
            raise ValueError(f"expected a JSON list or comma-separated values, not {text!r}")
        return tuple(value)
    parts = [part.strip() for part in text.split(",")]
    if not all(parts):
        raise ValueError(f"expected comma-separated values with none empty, not {text!r}")
    try:
        return tuple(element(part) for part in parts)
    except ValueError:
        raise ValueError(f"expected comma-separated numbers, not {text!r}") from None


def parse_value(item: str, field: dataclasses.Field, text: str) -> Any:
    """A `--set` VALUE parsed as its field's type (booleans: true/false; tuples: comma-separated or a JSON
    list; paths: the text; dicts and other None-default fields: JSON, or the text itself; null: None where
    the field may be None)."""
    default = field_default(field)
    kind = _annotation(field)
    try:
        if isinstance(default, bool):
            if text.lower() not in ("true", "false", "1", "0", "yes", "no"):
                raise ValueError("expected true or false")
            return text.lower() in ("true", "1", "yes")
        if isinstance(default, (int, float, str)):
            return type(default)(text)
        if text.strip().lower() in ("null", "none") and "None" in kind:
            return None
        if kind.startswith("tuple"):
            return _parse_tuple(text, float if kind.startswith("tuple[float") else str)
        if kind.startswith("Path"):
            return Path(text)
        if text[:1] in "{[0123456789-" or text in ("null", "true", "false"):
            return json.loads(text)
        return text
    except ValueError as error:
        raise InputError(f"--set {item!r}: {error}") from None


def setting_names(model: str) -> list[str]:
    """The names `--set NAME=VALUE` takes for `model` (its training settings and its own), sorted."""
    training, architecture = _fields(registry.get(model))
    not_settable = set(fields_with(registry.get(model).task.config_class, OPTION))
    return sorted({*(n for n in training if n not in not_settable), *architecture})


def parse_overrides(items: Sequence[str], model: str, given: set[str],
                    flags: dict[str, str] | None = None) -> dict[str, Any]:
    """`--set NAME=VALUE` items -> option values, NAME a training setting or a setting of `model`; a NAME
    also in `given` (an option's value; `flags` names its flag) or in two items is refused."""
    training, architecture = _fields(registry.get(model))
    not_settable = set(fields_with(registry.get(model).task.config_class, OPTION))
    fields = {**{n: f for n, f in training.items() if n not in not_settable}, **architecture}
    parsed: dict[str, Any] = {}
    for item in items:
        name, sep, text = item.partition("=")
        name = name.strip().replace("-", "_")
        if not sep:
            raise InputError(f"--set {item!r}: expected NAME=VALUE, e.g. --set dropout=0.3")
        if name not in fields:
            close = difflib.get_close_matches(name, list(fields), n=3, cutoff=0.6)
            hint = f"did you mean {' or '.join(close)}? " if close else ""
            raise InputError(f"--set {item!r}: --model {model} has no setting {name!r}; {hint}docs/training.md "
                             f"shows how to list its {len(fields)} settings")
        if name in given:
            flag = (flags or {}).get(name, "an option")
            raise InputError(f"--set {item!r}: {name} is given twice, by {flag} and by --set; give it once")
        if name in parsed:
            raise InputError(f"--set {item!r}: {name} is given twice, by two --set items; give it once")
        parsed[name] = parse_value(item, fields[name], text)
    return parsed


def train_config(overrides: Sequence[str] = (), flags: dict[str, str] | None = None, recipe: str = "paper",
                 **options: Any) -> TrainConfig:
    """The training config of `options["model"]` (default graph): training names become fields of its
    task's config class, the model's settings go to `architecture`, and `overrides` (`--set` items)
    to either; what neither gives comes from `recipe` (`recipes.RECIPES`, per protocol; "paper": the
    config defaults), the rest from the defaults. `flags` maps option names to the command-line flag
    to name in errors."""
    options = {key: value for key, value in options.items() if value is not None}
    model = options.setdefault("model", "graph")
    spec = registry.get(model)
    training, architecture_fields = _fields(spec)
    options.update(parse_overrides(overrides, model, set(options), flags))
    protocol = (options.get("protocol") or field_default(training["protocol"])) if "protocol" in training else None
    given = {**(options.get("architecture") or {}), **options}
    try:
        chosen = recipe_settings(recipe, model, protocol) if protocol else {}
    except ValueError as error:
        raise InputError(f"--recipe: {error}") from None
    options.update(applicable(chosen, given))
    if isinstance(options.get("trapezoid"), str):
        try:
            options["trapezoid"] = parse_trapezoid(options["trapezoid"])
        except ValueError as error:
            raise InputError(f"--trapezoid: {error}") from None
    kwargs: dict[str, Any] = {}
    architecture = dict(options.pop("architecture", None) or {})
    for name, value in options.items():
        if name in training:
            kwargs[name] = value
        elif name in architecture_fields:
            architecture[name] = value
        else:
            flag = (flags or {}).get(name, f"--set {name}")
            raise InputError(f"{flag} does not apply to --model {model}")
    return spec.task.config_class(**kwargs, architecture=architecture)


def read_cv(path: Path) -> dict[str, Any]:
    """A `stipgraph cv --json` result, checked to hold what a final run needs."""
    path = Path(path)
    try:
        result = json.loads(path.read_text())
    except (OSError, ValueError) as error:
        raise InputError(f"not a readable cross-validation result ({error})", path) from None
    if not isinstance(result, dict) or not {"train", "model", "calibration", "cache"} <= set(result):
        raise InputError("not a cross-validation result of `stipgraph cv` (no train, calibration or cache)", path)
    for key in ("train", "cache"):
        if not isinstance(result[key], dict):
            raise InputError(f"its {key} is {type(result[key]).__name__}, not the record `stipgraph cv` writes", path)
    if not isinstance(result["model"], str) or result["model"] not in registry.names():
        raise InputError(f"its model {result['model']!r:.60} is none of {', '.join(registry.names())}", path)
    check_calibration(result["calibration"], path, "its calibration")
    return result


def train_config_from_cv(path: Path, given: Sequence[str] = (), flags: dict[str, str] | None = None,
                         **runtime: Any) -> TrainConfig:
    """The final run of a cross-validation: the cv's model and settings, fitted on train and val, its
    temperature kept (`from_cv`); only `runtime` (cache, out, seed, resume) may be given beside it. `given`
    names the other options given, refused by their flags (`flags`: name -> flag, e.g. horizon_frames ->
    --horizon)."""
    if given:
        named = {"overrides": "--set", **(flags or {})}
        listed = ", ".join(named.get(name, "--" + name.replace("_", "-")) for name in given)
        raise InputError(f"--from-cv takes every setting from {path}; drop {listed} (or cross-validate with them)")
    result = read_cv(path)
    spec = registry.get(result["model"])
    settings = {**result["train"], **{k: v for k, v in runtime.items() if v is not None}}
    settings.update(train_splits=("train", "val"), from_cv=str(path))
    try:
        return spec.task.config_class.from_dict(settings)
    except (TypeError, ValueError) as error:
        raise InputError(f"its training settings do not fit this version of stipgraph ({error})", path) from None
