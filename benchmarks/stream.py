"""Online step latency of the graph stage (features given, one CPU thread) at 1, 10, 30 pedestrians -> JSON.

Milliseconds per frame, p50 and p99 of wall clock and CPU time, for 1, 10 and 30 pedestrians with N objects each.

Variants, measured interleaved in rounds so that the machine's load falls on all alike:
- `eager`: `OnlineGraphStep` (staggered chains, the exact equivalent of eval's windows) in PyTorch;
- `torchscript`: the same step traced and frozen (`torch.jit.optimize_for_inference`);
- `onnxruntime`: the same step exported to ONNX (`stipgraph export --format onnx`'s graph) in an
  onnxruntime session of one thread (`OnlinePredictor(..., onnxruntime=True)`);
- `window`: the naive exact alternative, `GraphIntentModel.forward` on each pedestrian's last T frames
  every frame (what an online user without recurrent state would run);
- `onnx:NAME`, for each `--onnx FILE`: a step exported earlier (`stipgraph export --format onnx`, say
  by another commit) of the same network and stride, fed the same frames: an A/B measured side by side;
- `VARIANT+GROUP`, with `--appearance GROUP` (orientation or all): each step variant of a network whose
  pedestrian input also has the group's appearance columns (`stipgraph train --appearance`), each frame
  built from its pedestrians' `Pedestrian(..., orientation=...)` the way `OnlinePredictor.update` does, that
  conversion timed with the step; `appearance_overhead` is its p50 over the plain variant's.
`latency_ms` is the `--report` variant. The network has random weights (latency does not depend on
them) unless `--checkpoint RUN` names a trained run; its dims are JAAD geometry mode's.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from machine import cpu_model  # noqa: E402

from stipgraph.graphmodel.models.graph import GraphIntentModel  # noqa: E402
from stipgraph.graphmodel.models.online import OnlineGraphStep  # noqa: E402
from stipgraph.graphmodel.settings.config import APPEARANCE_CHOICES  # noqa: E402
from stipgraph.graphmodel.settings.model import ModelConfig, settable_fields  # noqa: E402
from stipgraph.graphmodel.settings.recipes import recipe_settings  # noqa: E402
from stipgraph.graphmodel.tasks.appearance import appearance_width  # noqa: E402
from stipgraph.online.inputs import ORIENTATIONS, Pedestrian, pedestrian_columns  # noqa: E402
from stipgraph.online.runtime import OnnxRuntimeStep  # noqa: E402

DIMS = {"pedestrian_dim": 21, "context_dim": 17, "object_dim": 26}
"""JAAD geometry mode's pedestrian, context and object feature widths."""
VARIANTS = ("eager", "torchscript", "onnxruntime", "window")
STEP_VARIANTS = ("eager", "torchscript", "onnxruntime")
"""The variants that run the online step, which `--appearance` times again with the appearance columns."""


def build(args: argparse.Namespace, extra: int = 0) -> GraphIntentModel:
    """The network timed: a trained run's, or random weights of the recipe's (`extra` more pedestrian inputs)."""
    if args.checkpoint:
        from stipgraph.graphmodel.training import rundir

        run = rundir.load_run(Path(args.checkpoint))
        if run.network is None:
            raise SystemExit(f"{args.checkpoint} is not a neural run")
        return run.network.eval()
    torch.manual_seed(0)
    settable = set(settable_fields(ModelConfig))
    architecture = {name: value for name, value in recipe_settings(args.recipe, "graph", "paper").items()
                    if name in settable}
    given = {"hidden_size": args.hidden, "edge_dim": args.edge, "box_motion": args.box_motion or None}
    architecture.update({name: value for name, value in given.items() if value is not None})
    dims = dict(DIMS, pedestrian_dim=DIMS["pedestrian_dim"] + extra)
    config = ModelConfig(**dims, **architecture, horizon_frames=args.horizon)
    return GraphIntentModel(config).eval()


def frame(count: int, objects: int, config: ModelConfig, generator: torch.Generator) -> dict[str, torch.Tensor]:
    return {
        "pedestrian": torch.randn(count, config.pedestrian_dim, generator=generator),
        "context": torch.randn(count, config.context_dim, generator=generator),
        "objects": torch.randn(count, objects, config.object_dim, generator=generator),
        "spatial": torch.randn(count, objects, 8, generator=generator) * 0.3,
        "object_mask": torch.ones(count, objects, dtype=torch.bool),
        "context_spatial": torch.randn(count, 8, generator=generator) * 0.3,
        "object_class": torch.zeros(count, objects, dtype=torch.long),
    }


class Runner:
    """One variant at one pedestrian count: `step()` processes the next frame."""

    def __init__(self, variant: str, model: GraphIntentModel, count: int, args: argparse.Namespace,
                 sessions: dict[str, OnnxRuntimeStep]):
        variant, _, group = variant.partition("+")
        self.variant, self.model, self.count = variant, model, count
        self.groups = APPEARANCE_CHOICES[group] if group else ()
        self.pedestrians = [Pedestrian(str(i), (0.0, 0.0, 1.0, 1.0), orientation=ORIENTATIONS[i % 4] if i % 3 else None)
                            for i in range(count)]  # a third of them unknown
        generator = torch.Generator().manual_seed(count)
        self.frames = [frame(count, args.objects, model.config, generator) for _ in range(8)]
        self.tick = 0
        if variant == "window":
            generator = torch.Generator().manual_seed(count)
            self.window = {name: torch.stack([frame(count, args.objects, model.config, generator)[name]
                                              for _ in range(args.obs)], dim=1)
                           for name in self.frames[0]}
            return
        self.online = OnlineGraphStep(model, args.obs, args.stride)
        self.state = self.online.initial_state(count)
        self.history = self.online.initial_box_history(count)
        self.rows = torch.arange(count) * 7 + 3 * args.obs  # staggered tracks, all past T rows
        self.function = self.online
        if variant.startswith("onnx:"):
            path = args.onnx_files[variant]
            try:
                self.function = OnnxRuntimeStep.from_file(path, self.online.input_names, self.online.output_names,
                                                          threads=args.threads)
                self.function(*self._inputs())
            except Exception as error:  # names, shapes or types of another network's step
                print(f"stream.py: error: --onnx {path}: {str(error).strip().splitlines()[0]} (it must be a step of "
                      "this network and --stride)", file=sys.stderr)
                raise SystemExit(2) from None
        if variant == "onnxruntime":  # one export serves every pedestrian count: its P axis is dynamic
            key = f"{variant}+{group}" if group else variant
            if key not in sessions:
                sessions[key] = OnnxRuntimeStep(self.online, threads=args.threads)
            self.function = sessions[key]
        if variant == "torchscript":
            with warnings.catch_warnings(), torch.inference_mode():
                warnings.simplefilter("ignore")
                traced = torch.jit.trace(self.online, self._inputs(), check_trace=False)
                self.function = torch.jit.optimize_for_inference(torch.jit.freeze(traced))

    def _inputs(self) -> tuple[torch.Tensor, ...]:
        values = dict(self.frames[self.tick % len(self.frames)], row=self.rows, state=self.state,
                      box_history=self.history)
        if self.groups:  # the predictor's conversion: the pedestrians' flags as columns beside their features
            columns = pedestrian_columns(self.pedestrians, self.groups, self.tick)
            width = columns.shape[1]
            values["pedestrian"] = torch.cat([values["pedestrian"][:, :-width], torch.from_numpy(columns)], dim=1)
        return tuple(values[name] for name in self.online.input_names)

    def step(self) -> None:
        with torch.inference_mode():
            if self.variant == "window":  # the next frame joins the window, the oldest leaves
                new = self.frames[self.tick % len(self.frames)]
                self.window = {name: torch.cat([value[:, 1:], new[name].unsqueeze(1)], dim=1)
                               for name, value in self.window.items()}
                self.model(**self.window)
            else:
                out = self.function(*self._inputs())
                self.state = out[2]
                if self.online.history:
                    self.history = out[3]
                self.rows = self.rows + 1
        self.tick += 1


def _version(package: str) -> str | None:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return None


def summarise(wall: list[float], cpu: list[float]) -> dict[str, float]:
    wall_ms, cpu_ms = np.array(wall) * 1e3, np.array(cpu) * 1e3
    return {"p50": round(float(np.percentile(wall_ms, 50)), 4), "p99": round(float(np.percentile(wall_ms, 99)), 4),
            "cpu_p50": round(float(np.percentile(cpu_ms, 50)), 4), "cpu_p99": round(float(np.percentile(cpu_ms, 99)), 4),
            "steps": len(wall)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pedestrians", type=int, nargs="+", default=[1, 10, 30])
    parser.add_argument("--objects", type=int, default=10, help="object slots per pedestrian, all filled")
    parser.add_argument("--recipe", default="cv", choices=("cv", "paper"),
                        help="the network of `stipgraph train`'s recipe under the paper protocol (cv: hidden size 32, "
                             "edge dim 16, switching head, box and ego motion, pedestrian skip; paper: the paper's, "
                             "hidden size 64, edge dim 32)")
    parser.add_argument("--hidden", type=int, default=None, help="hidden size [default: the recipe's]")
    parser.add_argument("--edge", type=int, default=None, help="edge_dim [default: the recipe's]")
    parser.add_argument("--obs", type=int, default=30, help="observed frames T")
    parser.add_argument("--horizon", type=int, default=30, help="future frames K")
    parser.add_argument("--stride", type=int, default=1, help="window start every STRIDE rows: T/STRIDE chains")
    parser.add_argument("--box-motion", action="store_true", help="the box_motion switch (a box history per track)")
    parser.add_argument("--checkpoint", default=None, help="a trained run instead of random weights")
    parser.add_argument("--steps", type=int, default=200, help="timed frames per variant, count and round")
    parser.add_argument("--warmup", type=int, default=20)
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds of all variants")
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    parser.add_argument("--report", default="onnxruntime", choices=VARIANTS,
                        help="the variant `latency_ms` shows (default: the exported step in onnxruntime, the deployment "
                             "format)")
    parser.add_argument("--onnx", action="append", default=[], metavar="FILE",
                        help="also time this exported step (stipgraph export --format onnx, e.g. by another commit) "
                             "of the same network (--checkpoint the run it came from) and stride, as variant "
                             "onnx:NAME in the same rounds (repeatable)")
    parser.add_argument("--appearance", choices=("orientation", "all"), default=None,
                        help="also time every step variant of a network reading this appearance group, as "
                             "VARIANT+GROUP (random weights only)")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    if args.appearance and args.checkpoint:
        parser.error("--appearance times networks of random weights; drop --checkpoint")
    args.onnx_files = {f"onnx:{Path(name).name}": Path(name) for name in args.onnx}
    if len(args.onnx_files) != len(args.onnx):
        parser.error("--onnx files need distinct names")
    for path in args.onnx_files.values():
        if not path.is_file():
            parser.error(f"--onnx {path}: no such file")
    widened = [f"{variant}+{args.appearance}" for variant in args.variants
               if args.appearance and variant in STEP_VARIANTS]
    variants = list(args.variants) + list(args.onnx_files) + widened
    torch.set_num_threads(args.threads)
    model = build(args)
    wide_model = build(args, appearance_width(APPEARANCE_CHOICES[args.appearance])) if widened else None
    load_before = os.getloadavg()
    sessions: dict[str, OnnxRuntimeStep] = {}
    runners = {(variant, count): Runner(variant, wide_model if "+" in variant else model, count, args, sessions)
               for count in args.pedestrians for variant in variants}
    times: dict[tuple[str, int], tuple[list[float], list[float]]] = {key: ([], []) for key in runners}
    started = time.perf_counter()
    for _ in range(args.rounds):
        for key, runner in runners.items():
            for _ in range(args.warmup):
                runner.step()
            wall, cpu = times[key]
            for _ in range(args.steps):
                w0, c0 = time.perf_counter(), time.thread_time()
                runner.step()
                cpu.append(time.thread_time() - c0)
                wall.append(time.perf_counter() - w0)
    results = {variant: {str(count): summarise(*times[(variant, count)]) for count in args.pedestrians}
               for variant in variants}
    config = model.config
    chains = runners[next(iter(runners))].online.chains if hasattr(runners[next(iter(runners))], "online") else None
    report = results.get(args.report) or results[args.variants[0]]
    overhead = {variant: {count: round(value["p50"] / results[variant.partition("+")[0]][count]["p50"], 4)
                          for count, value in results[variant].items()} for variant in widened}
    print(json.dumps({
        "latency_ms": {count: {"p50": value["p50"], "p99": value["p99"]} for count, value in report.items()},
        "reported_variant": args.report if args.report in results else args.variants[0],
        "variants": results,
        "target": {"pedestrians": 10, "p50_ms": 1.0, "met": bool(report.get("10", {}).get("p50", 1e9) <= 1.0)},
        **({"appearance_overhead": overhead,
            "appearance_target": {"pedestrians": 10, "max_ratio": 1.05,
                                  "met": all(ratios.get("10", 0.0) <= 1.05 for ratios in overhead.values())}}
           if widened else {}),
        "settings": {"hidden_size": config.hidden_size, "edge_dim": config.edge_dim, "graph_layers": config.graph_layers,
                     "obs_frames": args.obs, "horizon_frames": config.horizon_frames, "stride": args.stride,
                     "chains_per_pedestrian": chains, "objects_per_pedestrian": args.objects,
                     "box_motion": config.box_motion, "ego_motion": config.ego_motion,
                     "future_head": config.future_head, "pedestrian_skip": config.pedestrian_skip,
                     "recipe": None if args.checkpoint else args.recipe, "appearance": args.appearance, "model": config.model, "threads": torch.get_num_threads(),
                     "checkpoint": args.checkpoint, "steps_per_point": args.steps * args.rounds},
        "machine": {"cpu": cpu_model(), "logical_cpus": os.cpu_count(), "torch": torch.__version__,
                    "onnxruntime": _version("onnxruntime"),
                    "cpu_capability": torch.backends.cpu.get_cpu_capability(),
                    "loadavg_before": [round(v, 2) for v in load_before],
                    "loadavg_after": [round(v, 2) for v in os.getloadavg()],
                    "seconds": round(time.perf_counter() - started, 1)},
    }, indent=1))


if __name__ == "__main__":
    main()
