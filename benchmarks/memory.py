"""Peak memory of geometry extraction and of training for 1x and 4x data, side by side, as one JSON object.

    python benchmarks/memory.py                                  # synthetic JAAD, 4 vs 16 videos of 120 frames
    python benchmarks/memory.py --source jaad --videos 10        # real JAAD annotations, 10 vs 40 videos

Every measurement runs in a fresh child process, so nothing else shares it: once with
`tracemalloc` (the peak of Python and numpy allocations; HDF5's and torch's own allocators are
not traced) and once without it for the resident set (peak RSS over the RSS after imports, the
peak reset through `/proc/self/clear_refs` where the kernel allows, else `ru_maxrss`).

- extraction: `run_features` in geometry mode over the whole root. Its per-video loop holds one
  video at a time (reader record, feature arrays, part file), so the traced peak and the loop's
  RSS growth (`loop_rss_growth_mb`, up to the join) should not depend on the number of videos:
  ratios (4x over 1x) near 1. Joining the parts into `X.h5` then adds RSS outside Python
  (HDF5's object copy and metadata cache) that rises with the objects copied and levels off.
- training: `train.run` for `--epochs` epochs, twice per data size: `resident` (resident_mb 0:
  every train and val track held from before the first epoch, so its peak grows with the number
  of windows) and `streaming` (tracks read from the cache through a store bounded to
  `--resident-mb` per split, epochs shuffled by chunks of videos). `held_arrays_mb` is the most
  bytes of track arrays the sample sets held at once; `track_loads` counts track reads. What
  still grows in streaming mode is per window, not per frame: the window list and the val
  predictions and targets (a few bytes per window-frame).
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path
from typing import Any

from machine import status_kb

from stipgraph.sample_data import unpack_bundled_jaad


def _reset_peak_rss() -> bool:
    """Reset the kernel's resident high-water mark (VmHWM) of this process; False if not allowed."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        return False
    return True


class MemoryProbe:
    """Peak traced allocations (with `trace`) or peak RSS growth of the code run inside it."""

    def __init__(self, trace: bool):
        self.trace = trace
        self.result: dict[str, Any] = {}

    def __enter__(self) -> "MemoryProbe":
        self.reset = _reset_peak_rss()
        self.baseline_kb = status_kb("VmRSS") or 0
        self.maxrss_before_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        if self.trace:
            tracemalloc.start()
        self.started = time.perf_counter()
        return self

    def __exit__(self, *exc: object) -> None:
        seconds = time.perf_counter() - self.started
        if self.trace:
            _, peak = tracemalloc.get_traced_memory()
            tracemalloc.stop()
            self.result = {"tracemalloc_peak_mb": peak / 2**20, "traced_seconds": seconds}
            return
        peak_kb = status_kb("VmHWM") if self.reset else None
        if peak_kb is None:
            peak_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        self.result = {
            "baseline_rss_mb": self.baseline_kb / 1024,
            "peak_rss_mb": peak_kb / 1024,
            "rss_growth_mb": max(peak_kb - self.baseline_kb, 0) / 1024,
            "rss_peak_source": "VmHWM after clear_refs" if self.reset else "ru_maxrss (includes imports)",
            "seconds": seconds,
        }


def child_extract(root: Path, out: Path, trace: bool) -> dict[str, Any]:
    """One geometry extraction of `root` into `out`, measured; untraced, also the peak RSS of the
    per-video loop alone (before the parts are joined into the cache)."""
    import h5py

    from stipgraph.extract import run as extraction
    from stipgraph.extract.config import FeaturesConfig

    importlib.import_module("stipgraph.extract.geometry")  # run_features imports it lazily: not part of the peak
    loop_peak_kb: list[int] = []
    original_assemble = extraction.assemble_cache

    def recording_assemble(*args: Any, **kwargs: Any) -> Any:
        loop_peak_kb.append(status_kb("VmHWM") or 0)
        return original_assemble(*args, **kwargs)

    extraction.assemble_cache = recording_assemble
    try:
        with MemoryProbe(trace) as probe:
            extraction.run_features(FeaturesConfig(dataset="jaad", root=root, out=out, progress=False))
    finally:
        extraction.assemble_cache = original_assemble
    result = dict(probe.result)
    if not trace and probe.reset and loop_peak_kb:
        result["loop_rss_growth_mb"] = max(loop_peak_kb[0] - probe.baseline_kb, 0) / 1024
    with h5py.File(out, "r") as handle:
        result.update(videos=int(handle.attrs["n_videos"]), tracks=int(handle.attrs["n_tracks"]))
        result["boxes"] = sum(
            int(track["frames"].shape[0]) for video in handle["videos"].values() for track in video["tracks"].values()
        )
    return {**result, "cache_mb": out.stat().st_size / 2**20}


def child_train(
    cache: Path, out: Path, trace: bool, epochs: int, obs: int, horizon: int, stride: int, resident_mb: float
) -> dict[str, Any]:
    """One training run on `cache`, measured, with the most bytes of track arrays its sample sets held."""
    import torch

    from stipgraph.graphmodel.training import train
    from stipgraph.graphmodel.settings.config import CrossingTrainConfig
    from stipgraph.graphmodel.tasks.crossing_samples import SampleSet

    torch.optim.Adam([torch.nn.Parameter(torch.zeros(1))])  # imports torch._dynamo (about 70 MB) before the baseline
    sets: list[SampleSet] = []
    original_init = SampleSet.__init__

    def recording_init(self: SampleSet, *args: Any, **kwargs: Any) -> None:
        original_init(self, *args, **kwargs)
        sets.append(self)

    SampleSet.__init__ = recording_init  # type: ignore[method-assign]
    cfg = CrossingTrainConfig(cache=cache, out=out, obs_frames=obs, horizon_frames=horizon, stride_frames=stride,
                      epochs=epochs, num_threads=1, progress=False, resident_mb=resident_mb)
    try:
        with MemoryProbe(trace) as probe:
            summary = train.run(cfg)
    finally:
        SampleSet.__init__ = original_init  # type: ignore[method-assign]
    held = sum(samples.store.peak_bytes for samples in sets)
    return {**probe.result, "train_windows": summary["train_windows"], "val_windows": summary["val_windows"],
            "held_arrays_mb": held / 2**20, "streaming": all(samples.streaming for samples in sets),
            "track_loads": sum(samples.store.loads for samples in sets), "seconds_train": summary["seconds"]}


def _run_child(args: list[str]) -> dict[str, Any]:
    command = [sys.executable, os.path.abspath(__file__), "--child", *args]
    done = subprocess.run(command, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"child {' '.join(args)} failed:\n{done.stderr[-4000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def _measure(args: list[str]) -> dict[str, Any]:
    """Traced and untraced runs of one child task, merged."""
    return {**_run_child(args + ["--trace"]), **_run_child(args)}


def make_synthetic_root(folder: Path, videos: int, frames: int, seed: int) -> Path:
    """A synthetic JAAD root of `videos` annotation-only videos (2 of every 4 train, 1 val, 1 test)."""
    from stipgraph.datasets.synth import generate

    return generate("jaad", folder, videos=videos, seed=seed, frames=frames, write_videos=False)


def make_jaad_subset(source: Path, folder: Path, videos: int) -> Path:
    """A JAAD root with the annotations of the first `videos` videos of the default train and
    val splits (three quarters train), the split files listing them."""
    from stipgraph.datasets import jaad

    splits = jaad.read_splits(source, "default")
    train = sorted(v for v, s in splits.items() if s == "train")
    val = sorted(v for v, s in splits.items() if s == "val")
    n_val = max(1, videos // 4)
    chosen = {"train": train[: videos - n_val], "val": val[:n_val]}
    if len(chosen["train"]) + len(chosen["val"]) < videos:
        raise SystemExit(f"{source} has fewer than {videos} train+val videos")
    for split, ids in chosen.items():
        for video_id in ids:
            for kind in ("annotations", "attributes", "traffic", "vehicle"):
                target = jaad.annotation_path(folder, kind, video_id)
                target.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(jaad.annotation_path(source, kind, video_id), target)
        split_dir = folder / "split_ids" / "default"
        split_dir.mkdir(parents=True, exist_ok=True)
        (split_dir / f"{split}.txt").write_text("".join(f"{v}\n" for v in ids), encoding="utf-8")
    return folder


def _ratios(small: dict[str, Any], large: dict[str, Any], keys: tuple[str, ...]) -> dict[str, float | None]:
    return {f"ratio_{key}": (large[key] / small[key] if small.get(key) else None) for key in keys}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--source", choices=("synth", "jaad"), default="synth")
    parser.add_argument("--jaad-root", type=Path, default=None, help="JAAD root [default: the bundled annotations]")
    parser.add_argument("--videos", type=int, default=None, help="videos of the 1x set (synth 4, jaad 10)")
    parser.add_argument("--scale", type=int, default=4, help="the larger set has this many times the videos")
    parser.add_argument("--frames", type=int, default=120, help="synthetic video length")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--epochs", type=int, default=1)
    parser.add_argument("--obs", type=int, default=16)
    parser.add_argument("--horizon", type=int, default=16)
    parser.add_argument("--stride", type=int, default=8)
    parser.add_argument("--no-training", action="store_true")
    parser.add_argument("--resident-mb", type=float, default=0.5,
                        help="streaming runs: memory budget for track arrays per split (MB)")
    parser.add_argument("--child", nargs="+", help=argparse.SUPPRESS)
    parser.add_argument("--trace", action="store_true", help=argparse.SUPPRESS)
    args, rest = parser.parse_known_args(argv)
    if args.child:
        task, *paths = args.child
        if task == "extract":
            result = child_extract(Path(paths[0]), Path(paths[1]), args.trace)
        else:
            result = child_train(Path(paths[0]), Path(paths[1]), args.trace, args.epochs, args.obs, args.horizon,
                                 args.stride, float(paths[2]))
        print(json.dumps(result))
        return
    if rest:
        parser.error(f"unknown arguments {rest}")
    small_n = args.videos or (4 if args.source == "synth" else 10)
    sizes = {"1x": small_n, f"{args.scale}x": small_n * args.scale}
    train_args = ["--epochs", str(args.epochs), "--obs", str(args.obs), "--horizon", str(args.horizon),
                  "--stride", str(args.stride)]
    report: dict[str, Any] = {
        "source": "synthetic jaad (annotations only)" if args.source == "synth" else f"jaad {args.jaad_root or 'bundled'}",
        "videos": sizes,
        "frames_per_video": args.frames if args.source == "synth" else "as recorded",
        "python": sys.version.split()[0],
    }
    extraction: dict[str, Any] = {}
    training: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="stipgraph-memory-") as tmp:
        if args.source == "jaad" and args.jaad_root is None:
            args.jaad_root = unpack_bundled_jaad(Path(tmp) / "bundled")
        for label, n in sizes.items():
            folder = Path(tmp) / f"root_{label}"
            if args.source == "synth":
                root = make_synthetic_root(folder, n, args.frames, args.seed)
            else:
                root = make_jaad_subset(args.jaad_root, folder, n)
            cache = Path(tmp) / f"cache_{label}.h5"
            extraction[label] = _measure(["extract", str(root), str(cache)])
            if not args.no_training:
                for mode, budget in (("resident", 0.0), ("streaming", args.resident_mb)):
                    run_dir = str(Path(tmp) / f"run_{label}_{mode}")
                    training.setdefault(mode, {})[label] = _measure(["train", str(cache), run_dir, str(budget)]
                                                                     + train_args)
    small, large = sizes
    keys = ("tracemalloc_peak_mb", "rss_growth_mb")
    extraction.update(_ratios(extraction[small], extraction[large], keys + ("loop_rss_growth_mb", "boxes")))
    extraction["flat"] = bool(extraction["ratio_tracemalloc_peak_mb"] < 1.5)
    extraction["note"] = (
        "the per-video loop holds one video at a time (loop_rss_growth_mb; tracemalloc peak = the largest "
        "video's); joining the parts into X.h5 adds RSS outside Python (HDF5's object copy and metadata cache), "
        "which rises with the number of objects copied and levels off (about +29 MB for all 206 shared JAAD videos)"
    )
    report["extraction"] = extraction
    if training:
        for runs in training.values():
            runs.update(_ratios(runs[small], runs[large], keys + ("held_arrays_mb", "train_windows")))
        training["resident"]["note"] = ("holds every train and val track (resident_mb 0): held_arrays_mb grows "
                                        "with the number of windows")
        training["streaming"]["note"] = (f"tracks stream from the cache through a store bounded to "
                                         f"{args.resident_mb} MB per split: held_arrays_mb stays under it")
        training["streaming"]["flat"] = bool(training["streaming"]["ratio_tracemalloc_peak_mb"] < 1.5)
        report["training"] = training
    print(json.dumps(report, indent=1, sort_keys=True))


if __name__ == "__main__":
    main()
