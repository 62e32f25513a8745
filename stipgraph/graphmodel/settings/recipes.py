"""Named settings of a model per protocol: `cv`, the settings chosen by grouped cross-validation over
every labelled JAAD video (docs/results.md; the default of `train` and `cv`), and `paper`, the
paper's network as published (the config classes' own defaults). Consumed by `options.train_config`,
which fills in a recipe's settings the user did not give."""

from __future__ import annotations

from typing import Any

RECIPES: dict[str, dict[str, dict[str, dict[str, Any]]]] = {
    "cv": {
        "graph": {
            # the two-state head trained branch by branch, its start branch weighted 6 times, box and
            # ego-compensated motion, the pedestrian's own state beside the graph's, neighbourhood dropout,
            # a smaller and more regularised network, and the wide path (the window's box-motion summary
            # shifting the head's now and hazard logits, and the start logit by the summary and the last frame's
            # scene context; its now shift is trained on every observed frame's label too)
            "paper": {"epochs": 8, "future_head": "switching", "switching_loss": "teacher", "onset_weight": 6.0,
                      "ego_motion": True, "box_motion": True, "pedestrian_skip": True, "neighbour_dropout": 0.85,
                      "hidden_size": 32, "edge_dim": 16, "dropout": 0.3, "weight_decay": 0.001, "input_noise": 0.1,
                      "node_dropout": 0.2, "aux_weight": 1.0, "observed_weight": 2.0,
                      "wide": True, "wide_hidden": 32, "wide_lr_scale": 10.0, "wide_weight_decay": 0.01,
                      "wide_start": True, "wide_observed": True},
            # the paper's network with box and ego-compensated motion
            "benchmark": {"epochs": 15, "ego_motion": True, "box_motion": True},
        },
    },
    "paper": {},
}
"""recipe -> model -> protocol -> settings (training fields and model switches alike)."""
DEFAULT_RECIPE = "cv"
REQUIRES: dict[str, dict[str, Any]] = {"wide_start": {"future_head": "switching", "wide": True},
                                        "wide_observed": {"future_head": "switching", "wide": True}}
"""A recipe setting that holds only beside these values: where the user changes one (`--set
future_head=gru`), the recipe does not give it either. Each rule is what `ModelConfig` itself refuses
(tests/test_graphmodel_recipes.py)."""
CHOSEN_BESIDE: dict[str, dict[str, Any]] = {"wide": {"future_head": "switching"}}
"""A recipe setting cross-validation chose only beside these values, though the model takes it without them
(the wide path shifts the paper's head too): where the user changes one, the recipe does not give it either."""


def applicable(chosen: dict[str, Any], given: dict[str, Any]) -> dict[str, Any]:
    """The recipe settings `chosen` that fill what the user did not give (`given`: name -> value), less those
    whose REQUIRES or CHOSEN_BESIDE the user's values break."""
    merged = {**chosen, **given}
    return {name: value for name, value in chosen.items() if name not in given
            and all(merged.get(key) == wanted
                    for key, wanted in {**REQUIRES.get(name, {}), **CHOSEN_BESIDE.get(name, {})}.items())}


def recipe_settings(recipe: str, model: str, protocol: str) -> dict[str, Any]:
    """The settings `recipe` gives `model` under `protocol` (empty where it has none)."""
    if recipe not in RECIPES:
        raise ValueError(f"recipe must be one of {sorted(RECIPES)}, not {recipe!r}")
    return dict(RECIPES[recipe].get(model, {}).get(protocol, {}))
