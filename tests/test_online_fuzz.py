"""Fuzz tests of the online predictor and of what compare reads, with the readers' rule: every case is
accepted with finite outputs in [0, 1], or refused with one line (an InputError), and nothing before is
lost. A predictor fed hypothesis-drawn streams of hostile calls must forecast, call for call, exactly as a
second predictor fed only the calls the first accepted."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from support.online_runs import train_run

from stipgraph.cli import main
from stipgraph.errors import InputError
from stipgraph.online import FrameObject, OnlinePredictor, Pedestrian

torch.set_num_threads(1)
FUZZ = settings(max_examples=40, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
WIDTH, HEIGHT = 1920, 1080

NUMBERS = st.one_of(
    st.floats(-3000, 3000, allow_nan=False),
    st.sampled_from([math.nan, math.inf, -math.inf, 1e30, -1e30, 0.0, 1920.0, 1080.0, 1e-300]),
    st.integers(-3000, 3000),
)
HOSTILE = st.one_of(NUMBERS, st.sampled_from(["10", "", None, True, (), [1, 2], {"a": 1}, b"4"]))


def mostly(good: st.SearchStrategy, bad: st.SearchStrategy) -> st.SearchStrategy:
    """`good` nine times in ten, `bad` otherwise: streams long enough to forecast, hostile calls among them."""
    return st.integers(0, 9).flatmap(lambda draw: bad if draw == 0 else good)


GOOD_BOXES = st.builds(lambda x, y, w, h: (x, y, x + w, y + h), st.floats(-300, 2100), st.floats(-300, 1200),
                       st.floats(0, 300), st.floats(0, 400))  # inside, across the edge or entirely outside
ANY_BOXES = st.one_of(GOOD_BOXES, st.tuples(NUMBERS, NUMBERS, NUMBERS, NUMBERS), st.lists(HOSTILE, max_size=5), HOSTILE)
ANY_PEDESTRIAN = st.one_of(
    st.builds(Pedestrian, st.one_of(st.sampled_from(["a", "b", "c", "d"]), st.sampled_from(["", None, 3, ("a",)])),
              ANY_BOXES, st.one_of(st.sampled_from([0, 1, 2]), HOSTILE), st.one_of(st.just(0.0), HOSTILE)),
    st.sampled_from([("a", (1, 2, 3, 4)), None, "a", 5]),
)
GOOD_PEDESTRIANS = st.lists(st.builds(Pedestrian, st.sampled_from(["a", "b", "c", "d"]), GOOD_BOXES,
                                      st.sampled_from([0, 1, 2])), max_size=4, unique_by=lambda p: p.track_id)
ANY_OBJECT = st.builds(FrameObject, st.sampled_from(["vehicle", "sign", "person", "car", "", 3]), ANY_BOXES, st.none(),
                       st.sampled_from([None, "v1", "v2", "", 7]))
GOOD_OBJECTS = st.lists(st.builds(FrameObject, st.sampled_from(["vehicle", "sign", "person"]), GOOD_BOXES, st.none(),
                                  st.sampled_from(["v1", "v2", "v3"])), max_size=3, unique_by=lambda o: o.track_id)
GOOD_CONTEXT = st.one_of(st.none(), st.dictionaries(
    st.sampled_from(["traffic_light", "vehicle_action", "ped_crossing", "traffic_known"]),
    st.sampled_from([-1, 0, 1]), max_size=3))
ANY_CONTEXT = st.one_of(HOSTILE, st.dictionaries(st.sampled_from(["traffic_light", "trafic_light", "road_type", ""]),
                                                 st.one_of(st.sampled_from([2, 3, 7, "red", "purple"]), HOSTILE),
                                                 max_size=3))
FRAME_NUMBERS = mostly(st.integers(0, 3), st.sampled_from([-1, math.nan, "3", 1e30, 2.0, 10**30, None, True]))
CALLS = st.lists(st.tuples(
    FRAME_NUMBERS,  # step to the next frame (a small int) or a hostile frame number
    mostly(GOOD_PEDESTRIANS, st.lists(ANY_PEDESTRIAN, max_size=4)),
    mostly(GOOD_OBJECTS, st.lists(ANY_OBJECT, max_size=3)),
    mostly(GOOD_CONTEXT, ANY_CONTEXT),
), min_size=1, max_size=25)


@pytest.fixture(scope="module")
def graph_run(tiny_cache, tmp_path_factory):
    return train_run(tiny_cache, tmp_path_factory.mktemp("fuzz_graph"))


@pytest.fixture(scope="module")
def predictors(graph_run):
    return OnlinePredictor.load(graph_run, WIDTH, HEIGHT), OnlinePredictor.load(graph_run, WIDTH, HEIGHT)


@FUZZ
@given(calls=CALLS)
def test_hostile_streams_are_accepted_with_probabilities_or_refused_changing_nothing(predictors, calls):
    subject, shadow = predictors
    subject.reset()
    shadow.reset()
    frame = 0
    for step, pedestrians, objects, context in calls:
        if isinstance(step, int) and not isinstance(step, bool) and step >= 0:
            number = frame + step  # the next frame, or a few later
            frame = number + 1
        else:
            number = step
        try:
            found = subject.update(number, pedestrians, objects, context)
        except InputError as error:
            assert "\n" not in str(error) and str(error)
            continue
        expected = shadow.update(number, pedestrians, objects, context)
        assert found.keys() == expected.keys()
        for track_id, forecast in found.items():
            assert np.all(np.isfinite(forecast.probabilities)) and np.all(np.isfinite(forecast.logits))
            assert np.all((forecast.probabilities >= 0) & (forecast.probabilities <= 1))
            assert np.array_equal(forecast.probabilities, expected[track_id].probabilities)
            assert forecast.rows == expected[track_id].rows


@FUZZ
@given(size=st.tuples(HOSTILE, HOSTILE), fps=st.one_of(st.none(), HOSTILE), scene=st.one_of(
    st.none(), HOSTILE, st.dictionaries(st.sampled_from(["road_type", "raod_type", "weather"]),
                                        st.one_of(st.sampled_from([-1, 0, 1, 5, "street", "motorway"]), HOSTILE),
                                        max_size=2)))
def test_hostile_sizes_rates_and_scenes_load_or_are_refused_in_one_line(graph_run, size, fps, scene):
    try:
        predictor = OnlinePredictor.load(graph_run, *size, fps=fps, scene=scene)
    except InputError as error:
        assert "\n" not in str(error)
        return
    forecast = predictor.update(0, [Pedestrian("a", (10.0, 10.0, 40.0, 90.0))])
    for value in forecast.values():
        assert np.all((value.probabilities >= 0) & (value.probabilities <= 1))


JSON_VALUES = st.recursive(st.one_of(st.none(), st.booleans(), st.integers(-5, 5), st.floats(allow_nan=True),
                                     st.text(max_size=4)),
                           lambda inner: st.one_of(st.lists(inner, max_size=3),
                                                   st.dictionaries(st.text(max_size=4), inner, max_size=3)),
                           max_leaves=6)


@FUZZ
@given(key=st.sampled_from(["value", "windows", "pooled_file", "auc", "onset", "accuracy_mean"]), value=JSON_VALUES)
def test_compare_takes_a_mutated_json_or_refuses_it_in_one_line(tmp_path_factory, key, value):
    folder = tmp_path_factory.mktemp("compare_fuzz")
    result = {"value": {"auc": 0.6, "accuracy_mean": 0.7, "onset": {"auc": 0.5}}, "windows": 4}
    if key in result:
        result[key] = value
    else:
        result["value"][key] = value
    arrays = {"window_video": np.array(["v1", "v1", "v2", "v2"]), "window_track": np.array(["t"] * 4),
              "window_start": np.arange(4), "labels": np.array([0, 1, 0, 1]), "prob": np.full((1, 4), 0.5),
              "videos": np.array(["v1", "v1", "v2", "v2"]), "onset": np.zeros(4, bool)}
    paths = []
    for name, content in (("good", {"value": {"auc": 0.5}, "windows": 4}), ("mutated", result)):
        path = folder / f"{name}.json"
        path.write_text(json.dumps(content))
        (folder / f"{name}.folds").mkdir()
        np.savez(folder / f"{name}.folds" / "pooled.npz", **arrays)
        paths.append(path)
    before = paths[1].read_bytes()
    out = folder / "out.json"
    done = CliRunner().invoke(main, ["compare", str(paths[0]), str(paths[1]), "--bootstrap", "5", "--json", str(out)])
    assert paths[1].read_bytes() == before
    if done.exit_code == 0:
        written = json.loads(out.read_text())
        assert written["windows"] == 4
        return
    assert done.exit_code == 2, (done.output, done.exception)
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in done.output
