"""Recipes: the cross-validated settings fill what the user did not give, per model and protocol; the
paper recipe is the config defaults; the command line names them."""

from __future__ import annotations

import pytest
from click.testing import CliRunner

from stipgraph.cli import main
from stipgraph.errors import InputError
from stipgraph.graphmodel.settings.config import CrossingTrainConfig, choices_of
from stipgraph.graphmodel.settings.model import ModelConfig
from stipgraph.graphmodel.settings.options import train_config
from stipgraph.graphmodel.settings.recipes import RECIPES, REQUIRES, recipe_settings


def test_cv_recipe_fills_only_what_is_not_given():
    chosen = train_config(recipe="cv", cache="c.h5", out="run")
    paper_settings = RECIPES["cv"]["graph"]["paper"]
    assert chosen.epochs == paper_settings["epochs"] and chosen.weight_decay == paper_settings["weight_decay"]
    assert chosen.architecture["future_head"] == "switching" and chosen.architecture["ego_motion"] is True
    given = train_config(["hidden_size=64", "future_head=gru"], recipe="cv", cache="c.h5", out="run", epochs=3)
    assert given.epochs == 3 and given.architecture["hidden_size"] == 64 and given.architecture["future_head"] == "gru"
    assert given.architecture["pedestrian_skip"] is True  # the rest of the recipe still applies
    assert chosen.architecture["wide"] is True and "wide" not in given.architecture  # chosen beside the switching head only
    assert chosen.architecture["wide_start"] is True and "wide_start" not in given.architecture
    assert chosen.architecture["wide_observed"] is True and "wide_observed" not in given.architecture
    narrow = train_config(["wide=false"], recipe="cv", cache="c.h5", out="run")
    assert narrow.architecture["future_head"] == "switching"  # the wide path's parts need it:
    assert "wide_start" not in narrow.architecture and "wide_observed" not in narrow.architecture
    benchmark = train_config(recipe="cv", cache="c.h5", out="run", protocol="benchmark")
    assert benchmark.architecture == {"ego_motion": True, "box_motion": True}
    assert benchmark.epochs == RECIPES["cv"]["graph"]["benchmark"]["epochs"]


def test_paper_recipe_and_other_models_keep_the_defaults():
    defaults = CrossingTrainConfig(cache="c.h5", out="run")
    paper = train_config(recipe="paper", cache="c.h5", out="run")
    assert paper == defaults and paper.architecture == {}
    assert train_config(recipe="cv", cache="c.h5", out="run", model="boosted").epochs == defaults.epochs
    assert recipe_settings("cv", "concat", "paper") == {}
    with pytest.raises(InputError, match="recipe"):
        train_config(recipe="best", cache="c.h5", out="run")


def test_train_help_names_the_recipes():
    result = CliRunner().invoke(main, ["train", "--help"])
    assert result.exit_code == 0 and "--recipe [cv|paper]" in result.output


@pytest.mark.parametrize("name", sorted(REQUIRES))
def test_each_requires_rule_is_what_model_config_itself_refuses(name):
    """A recipe setting's REQUIRES holds exactly where ModelConfig accepts the setting: with every required value
    it is accepted, and with any one of them changed ModelConfig refuses it."""
    base = dict(pedestrian_dim=4, context_dim=3, object_dim=9, **{name: True})
    needs = REQUIRES[name]
    ModelConfig(**base, **needs)
    for key, wanted in needs.items():
        others = [value for value in (choices_of(ModelConfig, key) or (True, False)) if value != wanted]
        assert others, key
        for other in others:
            with pytest.raises(ValueError):
                ModelConfig(**base, **{**needs, key: other})
