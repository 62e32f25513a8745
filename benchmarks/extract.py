"""Visual-mode extraction throughput on a synthetic 1920x1080 video vs the bare encoder forward pass, as one JSON object.

    python benchmarks/extract.py --frames 30 --batch-size 32 --input-size 112 --threads 2 --repeat 1

Measures, in one run and on the same encoders: (a) `visual.extract_video_visual` (random ResNet-18
encoders, `gt` segmenter) on an N-frame 1080p synthetic JAAD video: encoder images per second
(pedestrian crops + context and union-box masks), frames per second and its own timing
breakdown; (b) the bare forward pass of the same trunks on pre-made, already normalised float
tensors (in the channels-last layout `Encoder.encode` gives the trunk): the same number of images
per encoder, in batches of the same size at the same input resolution. `ratio` = pipeline
images/s over bare images/s (target >= 0.85); `ratio_vs_encode` uses `Encoder.encode` on
pre-made uint8 batches instead (which also pays the uint8 -> float normalisation the pipeline
pays). `encode_share` is the part of the pipeline's own time spent inside `Encoder.encode`: the
ratio it would reach if those calls ran at bare speed, measured within one call, so it does not
suffer from other processes slowing one measurement and not the other. Then, in a fresh child process per length, so nothing else shares the measurement: peak
resident memory (sampled every 20 ms) over the RSS after loading the encoders, for N and 4N
frames, with the bytes of the returned feature arrays, which do grow with the video, beside it.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import threading
import time
import tracemalloc
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stipgraph.datasets.registry import get_reader
from stipgraph.datasets.synth import generate
from stipgraph.extract.encoders import Encoder, load_encoder
from stipgraph.extract.segmenters import GroundTruthSegmenter
from stipgraph.extract.visual import extract_video_visual

WIDTH, HEIGHT = 1920, 1080
VIDEO_ID = "video_0001"
TARGET_RATIO = 0.85
M_MMAP_THRESHOLD = -3  # glibc mallopt parameter; setting it also turns off the dynamic threshold


def make_root(folder: Path, frames: int, seed: int) -> Path:
    """A one-video synthetic JAAD root of `frames` frames at 1920x1080."""
    return generate("jaad", folder, videos=1, seed=seed, frames=frames, width=WIDTH, height=HEIGHT)


def load_encoders(input_size: int, device: str) -> tuple[Encoder, Encoder]:
    """The two frozen encoders, random weights (nothing to download)."""
    return (load_encoder("random", role="appearance", seed=0, input_size=input_size, device=device),
            load_encoder("random", role="mask", seed=1, input_size=input_size, device=device))


def _sync(device: str) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def run_pipeline(root: Path, encoders: tuple[Encoder, Encoder], batch_size: int) -> tuple[float, dict, dict]:
    """One `extract_video_visual` call: seconds, its timings dict and the result."""
    video = get_reader("jaad").read_video(root, VIDEO_ID)
    timings: dict[str, float] = {}
    start = time.perf_counter()
    result = extract_video_visual(video, root / "JAAD_clips" / f"{VIDEO_ID}.mp4", GroundTruthSegmenter(),
                                  encoders[0], encoders[1], batch_size=batch_size, timings=timings)
    return time.perf_counter() - start, timings, result


def _batches(n_images: int, batch_size: int) -> list[int]:
    return [batch_size] * (n_images // batch_size) + ([n_images % batch_size] if n_images % batch_size else [])


def run_bare(encoder: Encoder, n_images: int, batch_size: int, pre_normalised: bool) -> float:
    """Seconds to encode `n_images` pre-made images in batches of `batch_size` (inputs made beforehand)."""
    rng = np.random.default_rng(0)
    size = encoder.input_size
    sizes = _batches(n_images, batch_size)
    if pre_normalised:  # the trunk alone, on float (B, 3, S, S) already on the device
        # channels-last strides, as Encoder.encode's permute of (B, S, S, 3) hands them to the trunk
        # (oneDNN runs that layout faster than contiguous NCHW, so NCHW would flatter the pipeline)
        inputs = [torch.randn(n, size, size, 3, generator=torch.Generator().manual_seed(i)).to(encoder.device)
                  .permute(0, 3, 1, 2) for i, n in enumerate(sizes)]
        _sync(str(encoder.device))
        start = time.perf_counter()
        with torch.inference_mode():
            for x in inputs:
                encoder.module(x)
        _sync(str(encoder.device))
        return time.perf_counter() - start
    images = [rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8) for n in sizes]  # what the pipeline hands over
    start = time.perf_counter()
    for batch in images:
        encoder.encode(batch)
    return time.perf_counter() - start


def output_bytes(result: dict[str, Any]) -> int:
    """Bytes of the feature arrays `extract_video_visual` returns (these grow with the video)."""
    total = result["context"].nbytes
    for arrays in result["tracks"].values():
        for value in arrays.values():
            total += sum(v.nbytes for v in value.values()) if isinstance(value, dict) else value.nbytes
    return int(total)


def _max_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: kilobytes


def current_rss_mb() -> float | None:
    """Resident set size now (Linux `/proc/self/statm`), or None elsewhere."""
    try:
        with open("/proc/self/statm") as handle:
            return int(handle.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return None


class RssSampler(threading.Thread):
    """Samples the resident set size every `interval` seconds until stopped; keeps the maximum."""

    def __init__(self, interval: float = 0.02):
        super().__init__(daemon=True)
        self.interval = interval
        self.peak = current_rss_mb() or 0.0
        self._stop_event = threading.Event()

    def run(self) -> None:
        while not self._stop_event.wait(self.interval):
            self.peak = max(self.peak, current_rss_mb() or 0.0)

    def stop(self) -> float:
        self._stop_event.set()
        self.join()
        self.peak = max(self.peak, current_rss_mb() or 0.0)
        return self.peak


def set_mmap_threshold(size: int) -> bool:
    """glibc only: serve allocations >= `size` bytes by mmap, with a fixed threshold; True if it took."""
    try:
        return bool(ctypes.CDLL("libc.so.6").mallopt(M_MMAP_THRESHOLD, int(size)))
    except (OSError, AttributeError):
        return False


def child_memory(root: Path, batch_size: int, input_size: int, device: str, mmap_threshold: int = 0,
                 trim: bool = True) -> dict[str, Any]:
    """In this (fresh) process: peak RSS before and during one extraction, and its tracemalloc peak
    (`trim` False: without the periodic malloc_trim of `visual.TRIM_EVERY_FRAMES`)."""
    from stipgraph.extract import visual

    if not trim:
        visual.TRIM_EVERY_FRAMES = 0
    fixed = set_mmap_threshold(mmap_threshold) if mmap_threshold else False
    encoders = load_encoders(input_size, device)
    for encoder in encoders:  # warm-up: lazy allocations of the forward pass happen before the baseline
        encoder.encode(np.zeros((batch_size, input_size, input_size, 3), np.uint8))
    baseline = current_rss_mb()
    sampler = RssSampler()
    sampler.start()
    tracemalloc.start()
    seconds, timings, result = run_pipeline(root, encoders, batch_size)
    _, traced_peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    peak = sampler.stop()
    if baseline is None:  # no /proc: fall back to the lifetime high-water mark
        baseline, peak = 0.0, _max_rss_mb()
    out_mb = output_bytes(result) / 2**20
    return {
        "frames": int(timings["frames"]),
        "malloc_mmap_threshold": int(mmap_threshold) if fixed else "glibc default (dynamic)",
        "trim_every_frames": visual.TRIM_EVERY_FRAMES,
        "seconds": round(seconds, 3),
        "images": int(timings["appearance_images"] + timings["mask_images"]),
        "baseline_rss_mb": round(baseline, 1),
        "peak_rss_mb": round(peak, 1),
        "growth_rss_mb": round(peak - baseline, 1),
        "output_arrays_mb": round(out_mb, 2),
        "growth_minus_output_mb": round(peak - baseline - out_mb, 1),
        "tracemalloc_peak_mb": round(traced_peak / 2**20, 1),
        "ru_maxrss_mb": round(_max_rss_mb(), 1),
    }


def measure_memory(root: Path, args: argparse.Namespace, mmap_threshold: int = 0, trim: bool = True) -> dict[str, Any]:
    """One extraction of `root` in a fresh child process; its memory report."""
    command = [sys.executable, os.path.abspath(__file__), "--child", str(root), "--batch-size", str(args.batch_size),
               "--input-size", str(args.input_size), "--threads", str(args.threads), "--device", args.device,
               "--child-mmap-threshold", str(mmap_threshold)] + ([] if trim else ["--child-no-trim"])
    done = subprocess.run(command, check=True, capture_output=True, text=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def measure_throughput(root: Path, args: argparse.Namespace) -> dict[str, Any]:
    """Pipeline and bare forward passes, interleaved `repeat` times; the fastest of each is kept."""
    encoders = load_encoders(args.input_size, args.device)
    for encoder in encoders:
        encoder.encode(np.zeros((args.batch_size, args.input_size, args.input_size, 3), np.uint8))
    best: dict[str, Any] = {}
    for _ in range(args.repeat):
        seconds, timings, _ = run_pipeline(root, encoders, args.batch_size)
        if "pipeline" not in best or seconds < best["pipeline"][0]:
            best["pipeline"] = (seconds, timings)
        counts = (int(timings["appearance_images"]), int(timings["mask_images"]))
        for key, pre_normalised in (("bare", True), ("encode", False)):
            bare = sum(run_bare(e, n, args.batch_size, pre_normalised) for e, n in zip(encoders, counts))
            best[key] = min(best.get(key, bare), bare)
    seconds, timings = best["pipeline"]
    images = int(timings["appearance_images"] + timings["mask_images"])
    named = ("decode_s", "segment_s", "crop_s", "encode_appearance_s", "encode_mask_s")
    breakdown = {k: round(timings[k], 4) for k in named}
    breakdown["other_s"] = round(seconds - sum(timings[k] for k in named), 4)
    frames = int(timings["frames"])
    encode_s = timings["encode_appearance_s"] + timings["encode_mask_s"]
    pipeline_rate, bare_rate, encode_rate = images / seconds, images / best["bare"], images / best["encode"]
    return {
        "pipeline": {
            "seconds": round(seconds, 3), "frames": frames, "images": images,
            "appearance_images": int(timings["appearance_images"]), "mask_images": int(timings["mask_images"]),
            "images_per_s": round(pipeline_rate, 2), "frames_per_s": round(frames / seconds, 3),
            "timings": breakdown,
            "per_frame_ms": {k[:-2]: round(1000 * v / frames, 2) for k, v in breakdown.items()},
        },
        "bare": {"seconds": round(best["bare"], 3), "images": images, "images_per_s": round(bare_rate, 2),
                 "encode_seconds": round(best["encode"], 3), "encode_images_per_s": round(encode_rate, 2)},
        "ratio": round(pipeline_rate / bare_rate, 4),
        "ratio_vs_encode": round(pipeline_rate / encode_rate, 4),
        "encode_share": round(encode_s / seconds, 4),
    }


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=30, help="N: frames of the throughput video (memory: N and 4N)")
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--input-size", type=int, default=112, help="encoder input side in pixels (224 = ImageNet)")
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    parser.add_argument("--repeat", type=int, default=1, help="interleaved repetitions; the fastest is reported")
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--seed", type=int, default=0, help="synthetic scene seed")
    parser.add_argument("--no-memory", action="store_true", help="skip the N / 4N memory runs")
    parser.add_argument("--mmap-threshold", type=int, default=0, metavar="BYTES",
                        help="also run the memory runs with glibc mallopt(M_MMAP_THRESHOLD, BYTES), e.g. 1048576")
    parser.add_argument("--child", type=Path, help=argparse.SUPPRESS)  # internal: one memory run on this root
    parser.add_argument("--child-mmap-threshold", type=int, default=0, help=argparse.SUPPRESS)
    parser.add_argument("--child-no-trim", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--compare-trim", action="store_true",
                        help="also run the memory runs without the periodic malloc_trim, side by side")
    parser.add_argument("--no-throughput", action="store_true", help="memory runs only")
    args = parser.parse_args(argv)
    if args.frames < 2 or args.batch_size < 1 or args.input_size < 32 or args.threads < 1 or args.repeat < 1:
        parser.error("need --frames >= 2, --batch-size >= 1, --input-size >= 32, --threads >= 1, --repeat >= 1")
    return args


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.child is not None:
        print(json.dumps(child_memory(args.child, args.batch_size, args.input_size, args.device,
                                      args.child_mmap_threshold, trim=not args.child_no_trim)))
        return
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="stipgraph-bench-extract-") as folder:
        short = make_root(Path(folder) / f"n{args.frames}", args.frames, args.seed)
        report: dict[str, Any] = {
            "benchmark": "extract",
            "video": {"width": WIDTH, "height": HEIGHT, "frames": args.frames, "source": "synth jaad, seed "
                      f"{args.seed}"},
            "encoder": "random resnet18 x2 (appearance, mask)", "segmenter": "gt",
            "batch_size": args.batch_size, "input_size": args.input_size, "threads": args.threads,
            "repeat": args.repeat, "device": args.device,
            "host": {"cpus": os.cpu_count(), "machine": platform.machine(), "torch": str(torch.__version__)},
        }
        if not args.no_throughput:
            report.update(measure_throughput(short, args))
            report["target_ratio"] = TARGET_RATIO
            report["meets_target"] = report["ratio"] >= TARGET_RATIO
        if not args.no_memory:
            long = make_root(Path(folder) / f"n{4 * args.frames}", 4 * args.frames, args.seed)
            thresholds = [0] + ([args.mmap_threshold] if args.mmap_threshold else [])
            trims = (True, False) if args.compare_trim else (True,)
            report["memory"] = [measure_memory(root, args, t, trim) for trim in trims for t in thresholds
                                for root in (short, long)]
    report["wall_s"] = round(time.perf_counter() - started, 1)
    print(json.dumps(report))


if __name__ == "__main__":
    main()
