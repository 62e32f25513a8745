"""Eval throughput on cached features, windows per second, as one JSON object.

    python benchmarks/eval.py                                      # bundled JAAD annotations, geometry cache, val
    python benchmarks/eval.py --split train --models graph concat gru_boxes --threads 1 --repeat 5
    python benchmarks/eval.py --cache out/jaad_val/jaad_geometry.h5 --keep out/bench_eval

Extracts the geometry cache of the 206 bundled JAAD videos (real annotations; `--cache` uses a cache of your
own instead), trains each model of `--models` for one epoch (`stipgraph train --epochs 1`, paper protocol,
observe 30, predict `--horizon`: a run folder to evaluate; its weights do not change the throughput), then
measures, best of `--repeat` in this process:

- predict: the run's predictor (`rundir.load_run(...).predict`: batches assembled from the resident track
  arrays, the model's forward pass in inference mode, `--batch-size` windows a batch) over the split's
  windows, already built. `windows_per_s` is the first model's.
- eval: the whole of `stipgraph eval` (`evaluate.run`): open and check the cache, load the run, build the
  split's windows from the cache, predict, every metric of the protocol and the onset subset, calibration
  (already fitted by training, so read, not refitted) and the video-bootstrap intervals (`--bootstrap`
  draws, eval's default 1000). `eval_windows_per_s` is the first model's.

Neither includes stage one (extraction, reported as `extract_seconds`) or the imports.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

from stipgraph.cache.reader import open_cache
from stipgraph.extract.config import FeaturesConfig
from stipgraph.extract.run import run_features
from stipgraph.graphmodel.evaluation import evaluate
from stipgraph.graphmodel.training import rundir, train
from stipgraph.graphmodel.settings.config import EvalConfig
from stipgraph.graphmodel.settings.options import train_config
from stipgraph.sample_data import unpack_bundled_jaad


def prepare_cache(folder: Path, args: argparse.Namespace) -> tuple[Path, float]:
    """The cache to evaluate on (`--cache`, or the bundled JAAD annotations' geometry cache) and its extraction
    seconds (0 when given or kept)."""
    if args.cache is not None:
        return Path(args.cache), 0.0
    out = folder / "jaad_geometry.h5"
    if out.is_file():
        return out, 0.0
    began = time.perf_counter()
    root = unpack_bundled_jaad(folder / "bundled")
    run_features(FeaturesConfig(dataset="jaad", root=root, out=out, progress=False))
    return out, time.perf_counter() - began


def best_of(repeat: int, work) -> tuple[float, Any]:
    """The fastest of `repeat` calls of `work()` in seconds, and the last result."""
    best, result = float("inf"), None
    for _ in range(repeat):
        began = time.perf_counter()
        result = work()
        best = min(best, time.perf_counter() - began)
    return best, result


def measure_model(model: str, cache: Path, folder: Path, args: argparse.Namespace) -> dict[str, Any]:
    """Train `model` one epoch, then time its predictor and the whole eval on `args.split`."""
    run_dir = folder / f"run_{model}"
    train_seconds = None  # a kept run (--keep) is not trained again
    if not (run_dir / "config.json").is_file():
        began = time.perf_counter()
        train.run(train_config(cache=cache, out=run_dir, model=model, horizon_frames=args.horizon, epochs=1,
                               num_threads=args.threads, device=args.device, progress=False))
        train_seconds = round(time.perf_counter() - began, 2)
    torch.set_num_threads(args.threads)
    loaded = rundir.load_run(run_dir, args.device, args.batch_size)
    settings = loaded.spec.task.eval_config(loaded.train, EvalConfig(cache=cache, checkpoint=run_dir,
                                                                     split=args.split), loaded.horizon)
    with open_cache(cache) as opened:
        samples = loaded.spec.task.sample_set(opened, args.split, settings)
    windows = len(samples)
    loaded.predict(samples, loaded.horizon)  # warm-up: first-call allocations are not throughput
    predict_seconds, _ = best_of(args.repeat, lambda: loaded.predict(samples, loaded.horizon))
    eval_cfg = EvalConfig(cache=cache, checkpoint=run_dir, split=args.split, batch_size=args.batch_size,
                          device=args.device, num_threads=args.threads, bootstrap=args.bootstrap)
    eval_seconds, result = best_of(args.repeat, lambda: evaluate.run(eval_cfg))
    return {
        "windows": windows,
        "predict_windows_per_s": round(windows / predict_seconds, 1),
        "predict_seconds": round(predict_seconds, 4),
        "eval_windows_per_s": round(windows / eval_seconds, 1),
        "eval_seconds": round(eval_seconds, 4),
        "auc": result.get("auc"),
        "one_epoch_train_seconds": train_seconds,
    }


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", type=Path, default=None, help="a feature cache (default: bundled JAAD, geometry)")
    parser.add_argument("--keep", type=Path, default=None, help="keep the cache and runs here, and reuse them")
    parser.add_argument("--models", nargs="+", default=["graph"], help="neural models of the registry")
    parser.add_argument("--split", default="val", choices=["train", "val"])
    parser.add_argument("--horizon", type=int, default=30, help="future frames K (paper protocol)")
    parser.add_argument("--batch-size", type=int, default=256, help="windows per forward pass (eval's default)")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeat", type=int, default=5, help="timings kept: the fastest of this many")
    parser.add_argument("--bootstrap", type=int, default=EvalConfig.bootstrap,
                        help="eval's video-bootstrap draws behind its intervals (0: none) [default: eval's, "
                             f"{EvalConfig.bootstrap}]")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="stipgraph_bench_eval_") as tmp:
        folder = Path(args.keep or tmp)
        folder.mkdir(parents=True, exist_ok=True)
        cache, extract_seconds = prepare_cache(folder, args)
        models = {model: measure_model(model, cache, folder, args) for model in args.models}
    first = models[args.models[0]]
    result = {
        "windows_per_s": first["predict_windows_per_s"],
        "eval_windows_per_s": first["eval_windows_per_s"],
        "model": args.models[0],
        "models": models,
        "extract_seconds": round(extract_seconds, 2),
        "settings": {"cache": str(args.cache) if args.cache else "bundled JAAD annotations, geometry mode",
                     "split": args.split, "protocol": "paper", "obs_frames": 30, "horizon": args.horizon,
                     "batch_size": args.batch_size, "threads": args.threads, "device": args.device,
                     "bootstrap": args.bootstrap,
                     "repeat": args.repeat},
        "machine": {"python": platform.python_version(), "torch": torch.__version__, "cpus": os.cpu_count(),
                    "load_average_1min": round(os.getloadavg()[0], 2)},
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
