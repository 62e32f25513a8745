"""A run folder and a stream of frames -> per pedestrian and frame, crossing probabilities for the next K frames.

The forecast at a frame is `eval`'s forecast for the window of the track's last T rows ending
there: features come from stage one's own functions over the history kept (`online.geometry`,
`online.visual`), and a recurrent graph or concat model runs its online step
(`graphmodel.models.online`: per track, staggered GRU chains, one per window start, advanced in
one batched pass per frame). Other models (temporal=false, gru_boxes, cnn1d, the classical
estimators) score a buffer of each track's last T feature rows with the run's own predictor. A run
trained with `--appearance` also reads each pedestrian's orientation (and appearance flags), given on
`Pedestrian`, unknown where left out, as the same columns `eval` appends (`tasks.appearance`).
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stipgraph.cache.reader import open_cache
from stipgraph.cache.spatial import context_spatial_vectors
from stipgraph.errors import InputError
from stipgraph.graphmodel.evaluation.evaluate import current_calibration
from stipgraph.graphmodel.models.online import OnlineGraphStep, supports_online_step
from stipgraph.graphmodel.scoring.calibrate import apply_temperature
from stipgraph.graphmodel.training import rundir
from stipgraph.online.geometry import GeometryFeatures
from stipgraph.online.inputs import (
    FrameFeatures,
    FrameObject,
    Pedestrian,
    Prediction,
    check_frame_number,
    check_image_size,
    is_integer,
    pedestrian_columns,
)
from stipgraph.online.runtime import OnnxRuntimeStep
from stipgraph.online.window import WindowBuffer

DEFAULT_PATIENCE = 30
"""Frames a track may go unseen before it is dropped (a later box with its id then starts a new track)."""


@dataclass
class TrackState:
    """What the predictor keeps of one live track: its slot in the state pool, rows seen, last frame."""

    slot: int
    rows: int = 0
    last_frame: int = -1


class OnlinePredictor:
    """Frame-by-frame crossing forecasts of a trained crossing run (see the module docstring).

    Build it with `OnlinePredictor.load(run_dir, width, height)`, then call `update` once per frame,
    frames strictly increasing; `reset` starts the next video. Before a track has T rows the
    forecast reads every row seen so far (`Prediction.complete` False); from its T-th row on,
    exactly the window `eval` scores. With `stride` s > 1 (recurrent models), a pedestrian
    carries ceil(T / s) chains instead of T, less work per frame, and the forecast between two
    complete windows reads the last T - s + 1 to T rows. `calibrated` applies the run's
    temperature (its calibration.json, fitted on val for the weights the run holds); `torchscript`
    runs the recurrent step traced and frozen (less Python per frame, the same numbers), `onnxruntime`
    exported to ONNX in an onnxruntime session of one thread (the fastest per frame at these sizes;
    the same numbers to float rounding).
    """

    def __init__(self, run: rundir.LoadedRun, features: Any, width: int, height: int, *,
                 patience: int = DEFAULT_PATIENCE, stride: int = 1, calibrated: bool = False,
                 horizon: int | None = None, device: str = "cpu", torchscript: bool = False,
                 onnxruntime: bool = False):
        if run.spec.task_name != "crossing":
            raise InputError(f"the online predictor runs crossing models; {run.spec.name} is of the "
                             f"{run.spec.task_name} task", path=run.run_dir)
        self.width, self.height, _ = check_image_size(width, height, getattr(features, "fps", 1.0))
        _check_options(patience, stride, horizon)
        self.run = run
        self.features = features
        self.patience = int(patience)
        self.obs_frames = int(run.train.obs_frames)
        self.horizon = run.horizon if horizon is None else int(horizon)
        if not 1 <= self.horizon <= run.horizon:
            raise InputError(f"horizon {self.horizon} frames is outside 1..{run.horizon}, the horizon this model was "
                             "trained for", path=run.weights_file)
        if not 1 <= stride <= self.obs_frames:
            raise InputError(f"stride must be in 1..{self.obs_frames} (the run observes {self.obs_frames} frames), "
                             f"not {stride}")
        self.temperature = 1.0
        if calibrated:
            record = current_calibration(run)
            if record is None:
                raise InputError("no calibration.json fitted for these weights; run `stipgraph eval` on val once",
                                 path=run.run_dir)
            self.temperature = float(record["temperature"])
        self.max_objects = max(int(run.config.get("max_objects") or 1), 1)
        self.appearance = tuple(getattr(run.train, "appearance_groups", ()))  # groups the run's pedestrian node reads
        self.device = torch.device(device)
        network = run.network
        self.step = OnlineGraphStep(network, self.obs_frames, stride).to(self.device) \
            if network is not None and supports_online_step(network) else None
        if torchscript and onnxruntime:
            raise InputError("choose one of torchscript and onnxruntime for the online step")
        self._run_step = self.step
        if self.step is not None and torchscript:
            self._run_step = self.step.traced()
        elif self.step is not None and onnxruntime:
            if self.device.type != "cpu":
                raise InputError(f"the onnxruntime step runs on the CPU, not {self.device}")
            self._run_step = OnnxRuntimeStep(self.step)
        self.buffer = None if self.step is not None else WindowBuffer(run, self.obs_frames, self.max_objects,
                                                                       width, height, self.appearance)
        self.tracks: dict[str, TrackState] = {}
        self._free: list[int] = []
        self._capacity = 0
        self._states = self._histories = None
        self.last_frame: int | None = None

    @classmethod
    def load(cls, checkpoint: str | Path, width: int, height: int, fps: float | None = None, *,
             scene: Mapping[str, Any] | None = None, patience: int = DEFAULT_PATIENCE, stride: int = 1,
             calibrated: bool = False, horizon: int | None = None, cache: str | Path | None = None,
             encoder: str | Path | None = None, weights: str | Path | None = None,
             device: str = "cpu", torchscript: bool = False, onnxruntime: bool = False) -> OnlinePredictor:
        """A predictor for a run folder (or a file in it), on `width` x `height` images at `fps` (default: the
        training cache's rate). Geometry mode needs nothing else. Visual mode rebuilds the run's two
        encoders from the identities its cache records (`random` seeds and ImageNet weights from
        `weights` or the torch cache directly; a `stipgraph pretrain` checkpoint from `encoder`)
        and reads the crop settings from the training cache (`cache`, default the path the run
        recorded). `scene`: video-level values of the first video (e.g. JAAD's road_type). Every argument
        is checked before the run is read: a bad one is an InputError naming it."""
        check_image_size(width, height, 1.0 if fps is None else fps)
        _check_options(patience, stride, horizon)
        run = rundir.load_run(Path(checkpoint), device=device)
        identity = run.config["cache"]
        fps = float(run.config.get("fps") or 30.0) if fps is None else float(fps)
        max_objects = int(run.config.get("max_objects") or 1)
        if identity["mode"] == "geometry":
            features = GeometryFeatures(identity["dataset"], width, height, fps, max_objects, patience)
        else:
            features = _visual_features(run, cache, encoder, weights, width, height, fps, max_objects, device)
        predictor = cls(run, features, width, height, patience=patience, stride=stride, calibrated=calibrated,
                        horizon=horizon, device=device, torchscript=torchscript,
                        onnxruntime=onnxruntime)
        predictor.reset(scene)
        return predictor

    @property
    def recurrent(self) -> bool:
        """True when the run's own online step carries the tracks (else a window buffer is scored)."""
        return self.step is not None

    def reset(self, scene: Mapping[str, Any] | None = None) -> None:
        """Forget every track and frame: the next `update` starts a new video with these scene values (checked
        first: bad ones are an InputError and the predictor is left as it was)."""
        self.features.check_scene(scene)
        self.features.reset(scene)
        for track_id in list(self.tracks):
            self._drop(track_id)
        self.last_frame = None

    def _drop(self, track_id: str) -> None:
        state = self.tracks.pop(track_id)
        if state.slot >= 0:
            self._free.append(state.slot)
        self.features.drop(track_id)
        if self.buffer is not None:
            self.buffer.drop(track_id)

    def _slot(self) -> int:
        if not self._free:
            grown = max(8, 2 * self._capacity)
            states = self.step.initial_state(grown).to(self.device)
            histories = self.step.initial_box_history(grown).to(self.device)
            if self._capacity:
                states[: self._capacity] = self._states
                histories[: self._capacity] = self._histories
            self._free = list(range(grown - 1, self._capacity - 1, -1))
            self._states, self._histories, self._capacity = states, histories, grown
        slot = self._free.pop()
        self._states[slot] = 0.0  # chains not started yet hold zeros, not a dropped track's states
        return slot

    def update(self, frame: int, pedestrians: Sequence[Pedestrian], objects: Sequence[FrameObject] = (),
               context: Mapping[str, Any] | None = None, image: np.ndarray | None = None) -> dict[str, Prediction]:
        """Forecasts of every pedestrian of this frame, by track id (see `Prediction`).

        `context`: the frame's context values by the names the dataset's reader uses (JAAD:
        the traffic flags, traffic_light, vehicle_action, traffic_known, vehicle_known; PIE adds
        obd_speed and heading_angle); `image`: (H, W, 3) uint8 RGB, visual mode only.

        Every argument is checked before anything changes: a refused call raises an InputError naming the
        argument and leaves the predictor as it was, so the stream can carry on. A box entirely outside the
        image is left out, as the readers leave it out (no forecast for that pedestrian at this frame).
        """
        frame = check_frame_number(frame, self.last_frame)
        checked = self.features.check(frame, pedestrians, objects, context, image)
        columns = pedestrian_columns([p for p, _ in checked.pedestrians], self.appearance, frame)  # before any change
        present = {p.track_id for p, _ in checked.pedestrians}
        unseen = {track_id: frame - state.last_frame - (track_id in present) for track_id, state in self.tracks.items()}
        for track_id in [track_id for track_id, frames in unseen.items() if frames > self.patience]:
            self._drop(track_id)  # unseen for more than `patience` frames: gone (if back now, a new track)
        features = self.features.frame(checked)
        if self.appearance:
            features = dataclasses.replace(features, pedestrian=np.concatenate([features.pedestrian, columns], axis=1))
        self.last_frame = frame
        ids = [p.track_id for p, _ in checked.pedestrians]
        for track_id in ids:
            if track_id not in self.tracks:
                self.tracks[track_id] = TrackState(self._slot() if self.step is not None else -1)
        if not ids:
            return {}
        if self.step is not None:
            logits, complete = self._step(ids, features)
        else:
            self.buffer.add(ids, features)
            logits, complete = self.buffer.predict(ids, self.horizon)
        probabilities = apply_temperature(logits, self.temperature)
        out = {}
        for index, track_id in enumerate(ids):
            state = self.tracks[track_id]
            state.rows += 1
            state.last_frame = frame
            out[track_id] = Prediction(track_id, probabilities[index], logits[index], bool(complete[index]), state.rows)
        return out

    def frame_inputs(self, ids: Sequence[str], features: FrameFeatures) -> dict[str, torch.Tensor]:
        """One frame's model inputs (FRAME_INPUTS layout) of the pedestrians `ids`, objects padded to N slots."""
        count = len(ids)
        slots = max(self.max_objects, max((len(rows) for rows in features.objects), default=0), 1)
        object_dim = int(self.run.config["cache"]["object_dim"])
        objects = np.zeros((count, slots, object_dim), np.float32)
        spatial = np.zeros((count, slots, 8), np.float32)
        mask = np.zeros((count, slots), bool)
        classes = np.zeros((count, slots), np.int64)
        for index in range(count):
            n = len(features.objects[index])
            objects[index, :n] = features.objects[index]
            spatial[index, :n] = features.spatial[index]
            classes[index, :n] = features.object_class[index]
            mask[index, :n] = True
        arrays = {
            "pedestrian": features.pedestrian,
            "context": np.repeat(features.context[None], count, axis=0),
            "objects": objects, "spatial": spatial, "object_mask": mask, "object_class": classes,
            "context_spatial": context_spatial_vectors(features.boxes, self.width, self.height),
        }
        return {name: torch.from_numpy(np.ascontiguousarray(value)).to(self.device) for name, value in arrays.items()}

    def _step(self, ids: Sequence[str], features: FrameFeatures) -> tuple[np.ndarray, np.ndarray]:
        inputs = self.frame_inputs(ids, features)
        slots = torch.tensor([self.tracks[track_id].slot for track_id in ids], device=self.device)
        inputs["row"] = torch.tensor([self.tracks[track_id].rows for track_id in ids], device=self.device)
        inputs["state"] = self._states[slots]
        inputs["box_history"] = self._histories[slots]
        with torch.inference_mode():
            out = self._run_step(*[inputs[name] for name in self.step.input_names])
        self._states[slots] = out[2]
        if self.step.history:
            self._histories[slots] = out[3]
        return out[0][:, : self.horizon].double().cpu().numpy(), out[1].cpu().numpy()


def _check_options(patience: Any, stride: Any, horizon: Any) -> None:
    """Patience a whole number of frames >= 0, stride and horizon whole numbers (their ranges need the run)."""
    if not is_integer(patience) or patience < 0:
        raise InputError(f"patience is {patience!r}, expected a whole number of frames >= 0")
    for name, value in (("stride", stride), ("horizon", horizon)):
        if not (is_integer(value) or (name == "horizon" and value is None)):
            raise InputError(f"{name} is {value!r}, expected a whole number of frames")


ENCODER_IDENTITY = re.compile(r"(appearance|mask|segmenter)=(\S+)")


def _visual_features(run: rundir.LoadedRun, cache: str | Path | None, encoder: str | Path | None,
                     weights: str | Path | None, width: int, height: int, fps: float, max_objects: int, device: str):
    """The visual feature source of a run: its encoders rebuilt and checked against the identities its cache
    recorded, the crop settings read from that cache."""
    from stipgraph.extract.encoders import load_encoder
    from stipgraph.online.visual import VisualFeatures

    path = Path(cache if cache is not None else run.train.cache)
    if not path.exists():
        raise InputError("visual mode reads the crop settings of the run's training cache, which is not there; "
                         "pass cache=PATH (--cache)", path=path)
    with open_cache(path) as opened:
        attrs = opened.attrs
        if opened.identity()["config_hash"] != run.config["cache"]["config_hash"]:
            raise InputError("is not the cache this run was trained on (another configuration)", path=path)
    recorded = dict(ENCODER_IDENTITY.findall(str(attrs["encoder"])))
    preprocessing = attrs["preprocessing"]
    encoders = {}
    for role in ("appearance", "mask"):
        identity = recorded.get(role, "")
        size = int(preprocessing[role]["input_size"])
        seed = re.fullmatch(r"resnet18/random/seed(\d+)", identity)
        if seed:
            encoders[role] = load_encoder("random", role=role, seed=int(seed.group(1)), input_size=size, device=device)
        elif identity.startswith("resnet18/imagenet1k_v1/"):
            encoders[role] = load_encoder("imagenet", weights, input_size=size, device=device)
        elif encoder is not None:
            encoders[role] = load_encoder(Path(encoder), role=role, input_size=size, device=device)
        else:
            raise InputError(f"the run's {role} encoder is {identity}; pass encoder=FILE (--encoder), the "
                             "`stipgraph pretrain` checkpoint it came from", path=path)
        if encoders[role].identity != identity:
            raise InputError(f"the {role} encoder loaded is {encoders[role].identity}, the run's cache was made "
                             f"with {identity}", path=path)
    return VisualFeatures(encoders["appearance"], encoders["mask"], width, height, fps, max_objects,
                          float(preprocessing["pedestrian_margin"]), bool(preprocessing.get("box_descriptors")))
