"""The demo: bundled JAAD annotation subset -> geometry cache -> trained graph model -> val metrics, then what
it made and the commands to run next with those paths."""

from __future__ import annotations

import json
import os
import shlex
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from stipgraph.sample_data import BUNDLED_FOLDER, unpack_bundled_jaad

CACHE_NAME = "jaad_demo.h5"
RUN_NAME = "run_paper_h30"
METRICS_NAME = "val_paper_h30.json"
TITLE = "paper protocol, observe 30 frames, predict 30 (the 29 default-split val videos)"


@dataclass
class DemoResult:
    """What the demo made: its titled eval results and the paths of its annotations, cache and run."""

    results: list[tuple[str, dict[str, Any]]]
    annotations: Path
    cache: Path
    run: Path
    metrics: Path
    video: str
    notices: list[str] = field(default_factory=list)


def _shown(path: Path) -> str:
    """A path as a person would paste it: relative to the working folder when inside it."""
    path = Path(os.path.abspath(path))
    try:
        return str(path.relative_to(Path.cwd()))
    except ValueError:
        return str(path)


def _demo_video(root: Path) -> str:
    """The val video the suggested `predict` renders: the shortest with a pedestrian that crosses (quick to
    render; ties to the fewest tracks, then the id)."""
    from stipgraph.datasets import jaad

    found = []
    for video_id in (root / "split_ids" / "default" / "val.txt").read_text().split():
        video = jaad.read_video(root, video_id)
        crosses = any(int(max(track.behaviour.get("cross", [0]), default=0)) == 1 for track in video.tracks)
        found.append((not crosses, video.n_frames, len(video.tracks), video_id))
    return min(found)[-1]


def run_demo(out: Path, epochs: int | None = None, say: Callable[[str], None] = print) -> DemoResult:
    """Features, training and val evaluation on the bundled JAAD annotations; `say` gets one line whenever the
    demo reuses what an earlier demo left (the annotations, the cache) or replaces its run."""
    from stipgraph.extract.config import FeaturesConfig
    from stipgraph.extract.run import run_features
    from stipgraph.graphmodel.evaluation import evaluate
    from stipgraph.graphmodel.settings.config import EvalConfig
    from stipgraph.graphmodel.settings.options import train_config
    from stipgraph.graphmodel.training import train

    out = Path(out)
    notices: list[str] = []

    def notice(line: str) -> None:
        notices.append(line)
        say(line)

    annotations = out / BUNDLED_FOLDER
    had_annotations = (annotations / "split_ids" / "default" / "train.txt").exists()
    root = unpack_bundled_jaad(out)
    if had_annotations:
        notice(f"reusing the JAAD annotations unpacked by an earlier demo at {_shown(root)}")
    cache = out / CACHE_NAME
    if cache.exists():
        notice(f"reusing the feature cache of an earlier demo, {_shown(cache)} (delete it to extract again)")
    else:
        run_features(FeaturesConfig(dataset="jaad", root=root, out=cache))
    run_dir = out / RUN_NAME
    if (run_dir / "config.json").exists():
        notice(f"replacing the earlier demo run in {_shown(run_dir)} (it is put back if this training fails)")
    options: dict[str, Any] = {"cache": cache, "out": run_dir, "protocol": "paper", "horizon_frames": 30}
    if epochs is not None:
        options["epochs"] = epochs
    train.run(train_config(recipe="cv", **options))  # the graph model as `stipgraph train` makes it
    metrics_file = out / METRICS_NAME
    metrics = evaluate.run(EvalConfig(cache=cache, checkpoint=run_dir, split="val", json_out=metrics_file))
    return DemoResult([(TITLE, metrics)], root, cache, run_dir, metrics_file, _demo_video(root), notices)


def command_prefix() -> tuple[str, str]:
    """How to call `stipgraph` and Python again the way this process was started (`.venv/bin/stipgraph` and
    `.venv/bin/python` after `make demo`), for commands a person can paste."""
    python = Path(sys.executable)
    script = python.parent / "stipgraph"
    return (_shown(script) if script.exists() else "stipgraph"), _shown(python)


def next_steps(result: DemoResult) -> list[str]:
    """The demo's closing lines: what it wrote where, and ready-to-paste commands that use those paths."""
    stipgraph, python = command_prefix()
    run, cache, root = _shown(result.run), _shown(result.cache), _shown(result.annotations)
    folder = Path(_shown(result.run)).parent
    video = result.video
    snippet = (f"from stipgraph import OnlinePredictor, Pedestrian; "
               f"p = OnlinePredictor.load({json.dumps(run)}, width=1920, height=1080); "
               'f = [p.update(t, [Pedestrian("ped_1", (810 + t, 402, 862 + t, 540))]) for t in range(40)][-1]; '
               'print(f["ped_1"].probabilities.round(3))')
    predict = [stipgraph, "predict", "--dataset", "jaad", "--root", root, "--video", video, "--checkpoint", run,
               "--out", str(folder / f"{video}.mp4")]
    export = [stipgraph, "export", "--checkpoint", run, "--format", "onnx", "--out", str(folder / "step.onnx")]
    return [
        "",
        "The demo wrote:",
        f"  run folder   {run}  (model.pt, config.json, metrics.csv, train.log, calibration.json)",
        f"  val figures  {_shown(result.metrics)}",
        f"  cache        {cache}  (+ {Path(cache).with_suffix('.parquet').name}; schema in docs/cache.md)",
        f"  annotations  {root}  (the bundled JAAD 2.0 annotations, no video clips)",
        "Next, paste any of these (they use the paths above):",
        f"  {shlex.join(predict)}",
        f"  {shlex.join(export)}",
        f"  {python} -c {shlex.quote(snippet)}",
        ("The forecast video of the first line is drawn on a blank canvas (the bundle has no clips); "
         "README.md, 'After the demo', says what else to run."),
    ]
