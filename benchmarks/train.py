"""One training epoch of the graph model on cached features against one of the end-to-end concat model on frames,
on the same synthetic windows, side by side in one run, as one JSON object.

    python benchmarks/train.py                                   # 2 synthetic 1920x1080 videos of 120 frames
    python benchmarks/train.py --videos 2 --frames 120 --batch-size 8 --input-size 112 --threads 1

Generates a synthetic JAAD root (`stipgraph.datasets.synth.generate`; real mp4 files, both videos in the train
split), runs stage one once (`stipgraph features --mode visual`, random ResNet-18 encoders, `gt` segmenter: the
cache the graph model trains on), then measures each side in a fresh child process of this script:

- cached (stage two, the paper's "train the graph on cached features"): open the cache, build the train
  sample set (paper-protocol windows: observe T, predict K, stride S), build the graph model and its optimiser,
  and train one epoch (forward and backward of every window, Adam steps). Stage one is not included: it runs
  once, and every later graph training reads its cache (its seconds are reported as `stage_one_seconds`).
- end_to_end (stage one's `stipgraph pretrain`, the paper's "pre-train concat end to end"): read the
  annotations and plan the same windows, build `extract.pretrain.ConcatPretrainModel` (two trainable ResNet-18,
  random init) and its optimiser, and train one epoch: decode the frames the windows observe, crop the
  pedestrians and draw the context masks, run both ResNet-18 forward and backward for every observed frame.

Neither side validates. Both use the same windows (`windows` of each side are reported, `same_windows` checks
them), batch size, hidden size, torch threads and device. `time_ratio` = end-to-end seconds / cached seconds.
Memory is the peak resident set of each fresh child (VmHWM, reset after the imports through
/proc/self/clear_refs where the kernel allows, else ru_maxrss): `peak_rss_mb` is the whole process, imports
included (torch alone is a few hundred MB that both sides pay alike); `training_peak_mb` is that peak over the
RSS after the imports, what the side's training itself took. `memory_ratio` = cached / end-to-end of
`training_peak_mb`; `memory_ratio_process` the same of `peak_rss_mb`. On CUDA, `cuda_peak_mb` is
torch.cuda.max_memory_allocated. Targets: time_ratio >= 100 and memory_ratio <= 1/20 (`meets_target`).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from machine import status_kb

TARGET_TIME_RATIO = 100.0
TARGET_MEMORY_RATIO = 1 / 20


class PeakRss:
    """The resident high-water mark of the code run inside it over the RSS it started from (VmHWM), and the peak
    of its anonymous memory (RssAnon, sampled every `interval` s: heap and mmap, no shared-library pages)."""

    def __init__(self, interval: float = 0.002):
        self.interval = interval

    def __enter__(self) -> PeakRss:
        try:
            Path("/proc/self/clear_refs").write_text("5")  # resets VmHWM to the current RSS
            self.source = "VmHWM after clear_refs"
        except OSError:
            self.source = "ru_maxrss (includes the imports)"
        self.baseline_mb = (status_kb("VmRSS") or 0) / 1024
        self.anon_baseline_mb = self.anon_peak_mb = (status_kb("RssAnon") or 0) / 1024
        self._stop = threading.Event()
        self._sampler = threading.Thread(target=self._sample, daemon=True)
        self._sampler.start()
        return self

    def _sample(self) -> None:
        while not self._stop.wait(self.interval):
            self.anon_peak_mb = max(self.anon_peak_mb, (status_kb("RssAnon") or 0) / 1024)

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._sampler.join()
        self.anon_peak_mb = max(self.anon_peak_mb, (status_kb("RssAnon") or 0) / 1024)
        peak_kb = status_kb("VmHWM") if self.source.startswith("VmHWM") else None
        self.peak_mb = (peak_kb or resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) / 1024


def warm_up_torch() -> None:
    """What any torch training pays once per process, before either side's baseline: the optimiser's lazy
    imports (torch._dynamo, ~150 MB of modules) on a one-number parameter."""
    import torch

    parameter = torch.nn.Parameter(torch.zeros(1))
    optimiser = torch.optim.Adam([parameter])
    (parameter * 2).sum().backward()
    optimiser.step()


def _sync(device: str) -> None:
    import torch

    if device.startswith("cuda"):
        torch.cuda.synchronize()


def child_cached(args: argparse.Namespace) -> dict[str, Any]:
    """In a fresh process: cache -> train sample set -> graph model -> one epoch, measured."""
    import numpy as np
    import torch

    from stipgraph.cache.reader import open_cache
    from stipgraph.graphmodel.training import engine, rundir, train
    from stipgraph.graphmodel.settings.options import train_config

    torch.set_num_threads(args.threads)
    cfg = train_config(cache=args.cache, out=Path(args.scratch) / "cached", model="graph", obs_frames=args.obs,
                       horizon_frames=args.horizon, stride_frames=args.stride, epochs=1, batch_size=args.batch_size,
                       hidden_size=args.hidden_size, num_threads=args.threads, device=args.device, progress=False)
    spec, cfg = train.resolve(cfg)
    train.seed_everything(0)
    warm_up_torch()
    with open_cache(cfg.cache) as cache:  # the index reader's lazy imports (pyarrow)
        cache.rows()
    with PeakRss() as memory:
        started = time.perf_counter()
        with open_cache(cfg.cache) as cache:
            samples = spec.task.sample_set(cache, cfg.train_splits, cfg, None)
            facts = spec.task.facts(cfg, samples, cache)
        model = rundir.build_network(spec, train.model_config(spec, cfg, facts)).to(cfg.device)
        model.set_feature_stats(samples.feature_stats())
        loss_fn = spec.task.loss(cfg, samples)
        optimiser = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        loaded = time.perf_counter()
        loss = engine.train_one_epoch(model, samples, loss_fn, optimiser, spec.task.inputs, cfg.batch_size,
                                      cfg.device, cfg.grad_clip, np.random.default_rng(0))
        _sync(args.device)
        finished = time.perf_counter()
    repeats = []
    for _ in range(args.repeat - 1):  # warm epochs, for the record: the first one above is what the ratio uses
        begin = time.perf_counter()
        engine.train_one_epoch(model, samples, loss_fn, optimiser, spec.task.inputs, cfg.batch_size, cfg.device,
                               cfg.grad_clip, np.random.default_rng(0))
        _sync(args.device)
        repeats.append(time.perf_counter() - begin)
    return {
        "seconds": finished - started, "load_and_build_seconds": loaded - started, "epoch_seconds": finished - loaded,
        "warm_epoch_seconds_min": min(repeats) if repeats else None, "windows": len(samples),
        "train_loss": loss, "parameters": sum(p.numel() for p in model.parameters()),
        **_memory(memory, args.device),
    }


def child_end_to_end(args: argparse.Namespace) -> dict[str, Any]:
    """In a fresh process: annotations -> window plans -> concat model with two trainable ResNet-18 -> one epoch on
    decoded frames, measured."""
    import numpy as np
    import torch

    from stipgraph.extract import pretrain
    from stipgraph.extract.encoders import imagenet_preprocessing, load_encoder
    from stipgraph.extract.segmenters import load_segmenter

    torch.set_num_threads(args.threads)
    cfg = pretrain.PretrainConfig(dataset="jaad", root=Path(args.root), out=Path(args.scratch) / "end_to_end",
                                  obs_frames=args.obs, horizon_frames=args.horizon, stride_frames=args.stride,
                                  batch_size=args.batch_size, input_size=args.input_size, init="random",
                                  hidden_size=args.hidden_size, num_threads=args.threads, device=args.device,
                                  progress=False, offline=True)
    cfg.check()
    torch.manual_seed(0)
    device = torch.device(args.device)
    warm_up_torch()
    with PeakRss() as memory:
        started = time.perf_counter()
        plans = pretrain._split_plans(cfg, "train", np.random.default_rng(0))
        segmenter = load_segmenter("gt")
        trunks = {}
        for seed, role in enumerate(("appearance", "mask")):
            encoder = load_encoder("random", role=role, seed=seed, input_size=args.input_size, device=device)
            trunks[role] = encoder.module.requires_grad_(True)  # trained end to end, as pretrain does
        model = pretrain.ConcatPretrainModel(trunks["appearance"], trunks["mask"],
                                             imagenet_preprocessing(args.input_size), args.hidden_size,
                                             args.horizon).to(device)
        optimiser = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        pos_weight = torch.tensor(pretrain._positive_weight(plans), dtype=torch.float32, device=device)
        loaded = time.perf_counter()
        tally = pretrain._run_split(model, plans, segmenter, cfg, optimiser, pos_weight, "end-to-end epoch")
        _sync(args.device)
        finished = time.perf_counter()
    return {
        "seconds": finished - started, "load_and_build_seconds": loaded - started, "epoch_seconds": finished - loaded,
        "windows": tally.windows, "images": 2 * args.obs * tally.windows,
        "train_loss": tally.summary("train")["train_loss"], "parameters": sum(p.numel() for p in model.parameters()),
        **_memory(memory, args.device),
    }


def _memory(memory: PeakRss, device: str) -> dict[str, Any]:
    import torch

    record = {"baseline_rss_mb": round(memory.baseline_mb, 1), "peak_rss_mb": round(memory.peak_mb, 1),
              "training_peak_mb": round(memory.peak_mb - memory.baseline_mb, 1), "rss_source": memory.source,
              "anon_peak_mb": round(memory.anon_peak_mb - memory.anon_baseline_mb, 1)}
    if device.startswith("cuda"):
        record["cuda_peak_mb"] = round(torch.cuda.max_memory_allocated() / 2**20, 1)
    return record


def run_child(side: str, args: argparse.Namespace, root: Path, cache: Path, scratch: Path) -> dict[str, Any]:
    """One side in a fresh child process of this script; its JSON record."""
    command = [sys.executable, os.path.abspath(__file__), "--child", side, "--root", str(root), "--cache", str(cache),
               "--scratch", str(scratch), *_shared_flags(args)]
    done = subprocess.run(command, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise SystemExit(f"{side} child failed:\n{done.stderr[-4000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def _shared_flags(args: argparse.Namespace) -> list[str]:
    return ["--obs", str(args.obs), "--horizon", str(args.horizon), "--stride", str(args.stride),
            "--batch-size", str(args.batch_size), "--hidden-size", str(args.hidden_size),
            "--input-size", str(args.input_size), "--threads", str(args.threads), "--device", args.device,
            "--repeat", str(args.repeat)]


def prepare(folder: Path, args: argparse.Namespace) -> tuple[Path, Path, dict[str, float]]:
    """The synthetic root and its visual cache (stage one, once); the seconds each took."""
    from stipgraph.datasets.synth import generate
    from stipgraph.extract.config import FeaturesConfig
    from stipgraph.extract.run import run_features

    if (folder / "visual.h5").is_file():  # --keep: made by an earlier run of the same settings
        return folder / "root", folder / "visual.h5", {}
    began = time.perf_counter()
    root = generate("jaad", folder / "root", videos=args.videos, seed=args.seed, frames=args.frames,
                    width=args.width, height=args.height)
    generated = time.perf_counter()
    cache = run_features(FeaturesConfig(dataset="jaad", root=root, out=folder / "visual.h5", mode="visual",
                                        encoder="random", input_size=args.input_size, progress=False, offline=True))
    return root, cache, {"generate_seconds": generated - began, "stage_one_seconds": time.perf_counter() - generated}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--videos", type=int, default=2, help="synthetic videos (2 of every 4 are train)")
    parser.add_argument("--frames", type=int, default=120)
    parser.add_argument("--width", type=int, default=1920)
    parser.add_argument("--height", type=int, default=1080)
    parser.add_argument("--seed", type=int, default=0, help="synthetic scenes")
    parser.add_argument("--obs", type=int, default=8, help="observed frames T")
    parser.add_argument("--horizon", type=int, default=8, help="predicted frames K")
    parser.add_argument("--stride", type=int, default=8)
    parser.add_argument("--batch-size", type=int, default=8, help="windows per step, both sides")
    parser.add_argument("--hidden-size", type=int, default=64, help="GRU and node size, both sides")
    parser.add_argument("--input-size", type=int, default=112, help="ResNet-18 input side (stage one and end to end)")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads, both sides")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeat", type=int, default=3, help="cached side: warm epochs after the measured one")
    parser.add_argument("--keep", type=Path, default=None,
                        help="keep the synthetic root and cache in this folder, and reuse them when there")
    parser.add_argument("--cached-only", action="store_true", help="measure the cached side alone")
    parser.add_argument("--child", choices=["cached", "end_to_end"], help=argparse.SUPPRESS)
    parser.add_argument("--root", help=argparse.SUPPRESS)
    parser.add_argument("--cache", help=argparse.SUPPRESS)
    parser.add_argument("--scratch", help=argparse.SUPPRESS)
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    if args.child:
        record = (child_cached if args.child == "cached" else child_end_to_end)(args)
        print(json.dumps(record))
        return
    with tempfile.TemporaryDirectory(prefix="stipgraph_bench_train_") as tmp:
        folder = Path(args.keep or tmp)
        root, cache, preparation = prepare(folder, args)
        cached = run_child("cached", args, root, cache, folder)
        end_to_end = run_child("end_to_end", args, root, cache, folder) if not args.cached_only else None
    if end_to_end is None:
        print(json.dumps({"cached": cached, "preparation": preparation}, indent=2))
        return
    time_ratio = end_to_end["seconds"] / cached["seconds"]
    memory_ratio = cached["training_peak_mb"] / end_to_end["training_peak_mb"]
    result = {
        "time_ratio": round(time_ratio, 1),
        "memory_ratio": round(memory_ratio, 4),
        "memory_ratio_anon": round(cached["anon_peak_mb"] / max(end_to_end["anon_peak_mb"], 1e-9), 4),
        "memory_ratio_process": round(cached["peak_rss_mb"] / end_to_end["peak_rss_mb"], 4),
        "epoch_time_ratio": round(end_to_end["epoch_seconds"] / cached["epoch_seconds"], 1),
        "meets_target": time_ratio >= TARGET_TIME_RATIO and memory_ratio <= TARGET_MEMORY_RATIO,
        "target": {"time_ratio": TARGET_TIME_RATIO, "memory_ratio": TARGET_MEMORY_RATIO},
        "same_windows": cached["windows"] == end_to_end["windows"],
        "cached": {key: _rounded(value) for key, value in cached.items()},
        "end_to_end": {key: _rounded(value) for key, value in end_to_end.items()},
        "preparation": {key: round(value, 2) for key, value in preparation.items()},
        "settings": {key: getattr(args, key) for key in ("videos", "frames", "width", "height", "seed", "obs",
                                                         "horizon", "stride", "batch_size", "hidden_size",
                                                         "input_size", "threads", "device", "repeat")},
        "machine": {"python": platform.python_version(), "torch": __import__("torch").__version__,
                    "cpus": os.cpu_count(), "load_average_1min": round(os.getloadavg()[0], 2)},
    }
    print(json.dumps(result, indent=2))


def _rounded(value: Any) -> Any:
    return round(value, 4) if isinstance(value, float) else value


if __name__ == "__main__":
    main()
