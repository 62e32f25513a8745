"""The demo: bundled JAAD annotation subset -> geometry cache -> trained graph model -> val metrics."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from stipgraph.sample_data import unpack_bundled_jaad


def run_demo(out: Path, epochs: int | None = None) -> list[tuple[str, dict[str, Any]]]:
    """Features, training and val evaluation on the bundled JAAD annotations; returns titled results."""
    from stipgraph.extract.config import FeaturesConfig
    from stipgraph.extract.run import run_features
    from stipgraph.graphmodel.evaluation import evaluate
    from stipgraph.graphmodel.training import train
    from stipgraph.graphmodel.settings.config import EvalConfig
    from stipgraph.graphmodel.settings.options import train_config

    out = Path(out)
    root = unpack_bundled_jaad(out)
    cache = out / "jaad_demo.h5"
    if not cache.exists():
        run_features(FeaturesConfig(dataset="jaad", root=root, out=cache))
    results = []
    run_dir = out / "run_paper_h30"
    options: dict[str, Any] = {"cache": cache, "out": run_dir, "protocol": "paper", "horizon_frames": 30}
    if epochs is not None:
        options["epochs"] = epochs
    train.run(train_config(recipe="cv", **options))  # the graph model as `stipgraph train` makes it
    metrics = evaluate.run(EvalConfig(cache=cache, checkpoint=run_dir, split="val", json_out=out / "val_paper_h30.json"))
    results.append(("paper protocol, observe 30 frames, predict 30 (the 29 default-split val videos)", metrics))
    return results
