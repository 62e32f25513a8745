"""Simulated scenes -> JAAD 2.0 and PIE roots in their own on-disk formats (annotation XML plus videos), and
the filming of a scene that every format writer shares (`film`, `Footage`)."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from stipgraph.cache.schema import APPEARANCE_FIELDS, ORIENTATION_FIELDS
from stipgraph.datasets.manifest import load_manifest
from stipgraph.datasets.synth.render import View, render_view
from stipgraph.datasets.synth.scene import Agent, Scene, facing

TIMESTAMP = "2020-01-01 00:00:00.000000+00:00"
OCCLUSION_WORDS = ("none", "part", "full")


@dataclass
class Footage:
    """Per-agent boxes and occlusion of one camera over a whole video."""

    boxes: dict[int, dict[int, tuple[float, float, float, float]]] = field(default_factory=dict)
    occlusion: dict[int, dict[int, int]] = field(default_factory=dict)
    members: dict[int, dict[int, dict[int, tuple[float, float, float, float]]]] = field(default_factory=dict)


def film(scene: Scene, view: str, video: Path | None, on_frame: Callable[[int, View], None] | None = None) -> Footage:
    """Render every frame of one camera, optionally encode it to `video` (mp4v), collect the boxes."""
    writer = None
    if video is not None:
        video.parent.mkdir(parents=True, exist_ok=True)
        writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), scene.fps, (scene.width, scene.height))
        if not writer.isOpened():
            raise RuntimeError(f"OpenCV cannot write {video}")
    footage = Footage()
    try:
        for t in range(scene.n_frames):
            frame = render_view(scene, t, view)
            if writer is not None:
                writer.write(frame.image)
            for agent_id, box in frame.boxes.items():
                footage.boxes.setdefault(agent_id, {})[t] = box
                footage.occlusion.setdefault(agent_id, {})[t] = frame.occlusion[agent_id]
            for agent_id, members in frame.member_boxes.items():
                for member, box in members.items():
                    footage.members.setdefault(agent_id, {}).setdefault(member, {})[t] = box
            if on_frame is not None:
                on_frame(t, frame)
    finally:
        if writer is not None:
            writer.release()
    return footage


def split_of(index: int) -> str:
    """Deterministic split of the index-th video: 2 of every 4 train, then val, then test."""
    return {2: "val", 3: "test"}.get(index % 4, "train")


def _ego_action(scene: Scene, t: int) -> str:
    speed, acceleration = scene.ego_speed[t], scene.ego_acceleration[t]
    if speed < 0.3:
        return "stopped"
    if acceleration < -0.5:
        return "decelerating"
    if acceleration > 0.5:
        return "accelerating"
    return "moving_slow" if speed < 6.0 else "moving_fast"


def _write_xml(path: Path, element: ET.Element) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(ET.tostring(element, encoding="utf-8"))


def _number(value: float) -> str:
    return f"{round(float(value)):.1f}"


def _box_element(parent: ET.Element, frame: int, box, occluded: int, outside: int = 0) -> ET.Element:
    x1, y1, x2, y2 = box
    return ET.SubElement(parent, "box", {
        "frame": str(frame), "keyframe": "1", "occluded": str(occluded), "outside": str(outside),
        "xbr": _number(x2), "xtl": _number(x1), "ybr": _number(y2), "ytl": _number(y1),
    })


def _attribute(parent: ET.Element, name: str, value: str) -> None:
    ET.SubElement(parent, "attribute", {"name": name}).text = value


def _meta(root: ET.Element, task_id: int, name: str, scene: Scene, labels: dict[str, list[str]],
          video_attributes: dict[str, str] | None) -> None:
    meta = ET.SubElement(root, "meta")
    task = ET.SubElement(meta, "task")
    for tag, text in (("id", str(task_id)), ("name", name), ("size", str(scene.n_frames)), ("mode", "interpolation"),
                      ("overlap", "5"), ("bugtracker", None), ("flipped", "False"), ("created", TIMESTAMP),
                      ("updated", TIMESTAMP), ("source", f"data/{name}.mp4")):
        ET.SubElement(task, tag).text = text
    labels_element = ET.SubElement(task, "labels")
    for label, attributes in labels.items():
        label_element = ET.SubElement(labels_element, "label")
        ET.SubElement(label_element, "name").text = label
        attributes_element = ET.SubElement(label_element, "attributes")
        for spec in attributes:
            ET.SubElement(attributes_element, "attribute").text = spec
    segments = ET.SubElement(ET.SubElement(task, "segments"), "segment")
    for tag, text in (("id", "1"), ("start", "0"), ("stop", str(scene.n_frames - 1)), ("url", "http://localhost/")):
        ET.SubElement(segments, tag).text = text
    owner = ET.SubElement(task, "owner")
    ET.SubElement(owner, "username").text = "stipgraph-synth"
    ET.SubElement(owner, "email").text = "synth@example.invalid"
    size = ET.SubElement(task, "original_size")
    ET.SubElement(size, "width").text = str(scene.width)
    ET.SubElement(size, "height").text = str(scene.height)
    if video_attributes is not None:
        attributes_element = ET.SubElement(task, "video_attributes")
        for tag, text in video_attributes.items():
            ET.SubElement(attributes_element, tag).text = text
    ET.SubElement(meta, "dumped").text = TIMESTAMP


def _frames_of(boxes: dict[int, tuple]) -> list[int]:
    return sorted(boxes)


# ------------------------------------------------------------------------------------ JAAD


JAAD_LABELS = {
    "pedestrian": ["@text=id:", "@text=old_id:", "~select=action:standing,walking", "~select=nod:__undefined__,nodding",
                   "~select=look:not-looking,looking",
                   "~select=hand_gesture:__undefined__,greet,yield,rightofway,other",
                   "~select=reaction:__undefined__,clear_path,speed_up,slow_down",
                   "~select=cross:not-crossing,crossing", "~select=occlusion:none,part,full"],
    "ped": ["@text=id:", "@text=old_id:", "~select=occlusion:none,part,full"],
    "people": ["@text=id:", "@text=old_id:", "~select=occlusion:none,part,full"],
}


APPEARANCE_PROBABILITIES = {"clothes_below_knee": 0.2, "backpack": 0.2, "bag_hand": 0.1, "bag_shoulder": 0.15,
                            "cap": 0.1, "hood": 0.05, "sunglasses": 0.1, "phone": 0.1, "umbrella": 0.03}
"""Chance of each per-agent appearance flag that is not drawn from the agent's colours; others 0.02."""


def _appearance_flags(agent: Agent, number: int) -> dict[str, str]:
    """An agent's 20 appearance flags, fixed for the video: upper and lower clothes light or dark by
    the brightness of the colours it is drawn in, the rest drawn once from a generator of its own
    (seeded by the video number, the agent and its colours), so the scene's draws stay as they were."""
    upper, lower = (float(np.mean(color)) for color in agent.colors[:2])
    rng = np.random.default_rng([number, agent.agent_id, *(int(c) for color in agent.colors[:2] for c in color)])
    flags = {name: int(rng.random() < APPEARANCE_PROBABILITIES.get(name, 0.02)) for name in APPEARANCE_FIELDS}
    flags.update(clothes_upper_light=int(upper >= 128), clothes_upper_dark=int(upper < 128),
                 clothes_lower_light=int(lower >= 128), clothes_lower_dark=int(lower < 128))
    if flags["bag_hand"] or flags["bag_shoulder"]:
        side = "bag_right_side" if rng.random() < 0.5 else "bag_left_side"
        flags[side] = 1
    return {name: str(value) for name, value in flags.items()}


def _appearance_track(parent: ET.Element, track_id: str, label: str, old_id: str, agent: Agent, number: int,
                      frames: list[int]) -> None:
    """One `<track>` of an appearance file, every box's attributes in name order as JAAD writes them."""
    track = ET.SubElement(parent, "track", {"id": track_id, "label": label, "old_id": old_id})
    flags = _appearance_flags(agent, number)
    pose = facing(agent)
    for t in frames:
        values = {**flags, **{name: str(int(name == f"pose_{pose[t]}")) for name in ORIENTATION_FIELDS},
                  "frame": str(t)}
        ET.SubElement(track, "box", {name: values[name] for name in sorted(values)})


def write_jaad(root: Path, scenes: list[Scene], videos: bool = True) -> dict:
    """Write a JAAD 2.0 root; returns the per-video report (track counts, crossing frames)."""
    report: dict = {}
    split_lists: dict[str, list[str]] = {"train": [], "val": [], "test": []}
    for index, scene in enumerate(scenes):
        number = index + 1
        video_id = f"video_{number:04d}"
        footage = film(scene, "front", root / "JAAD_clips" / f"{video_id}.mp4" if videos else None)
        report[video_id] = _write_jaad_video(root, video_id, number, scene, footage)
        split_lists[split_of(index)].append(video_id)
    for split_type in load_manifest("jaad")["split_types"]:
        for split, ids in split_lists.items():
            path = root / "split_ids" / split_type / f"{split}.txt"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text("".join(f"{v}\n" for v in ids), encoding="utf-8")
    return report


def _write_jaad_video(root: Path, video_id: str, number: int, scene: Scene, footage: Footage) -> dict:
    annotations = ET.Element("annotations")
    ET.SubElement(annotations, "version").text = "1.1"
    _meta(annotations, number, video_id, scene, JAAD_LABELS,
          {"time_of_day": "daytime", "weather": scene.weather, "location": "street"})
    attributes_root = ET.Element("ped_attributes")
    appearance_root = ET.Element("pedestrian_appearance")
    counts = {"beh": 0, "ped": 0, "people": 0}
    stats = {"behaviour_frames": 0, "crossing_frames": 0, "crossing_tracks": 0, "tracks": {}}
    serial = 0
    for agent in scene.agents:
        if agent.kind not in ("pedestrian", "group") or agent.agent_id not in footage.boxes:
            continue
        frames = _frames_of(footage.boxes[agent.agent_id])
        if len(frames) < 2:
            continue
        serial += 1
        if agent.kind == "group":
            label, kind, track_id, old_id = "people", "people", f"0_{number}_{serial}p", f"people{counts['people'] + 1}"
        elif agent.role == "bystander":
            label, kind, track_id, old_id = "ped", "ped", f"0_{number}_{serial}", f"ped{counts['ped'] + 1}"
        else:
            label, kind = "pedestrian", "beh"
            track_id, old_id = f"0_{number}_{serial}b", f"pedestrian{counts['beh'] + 1}"
        counts[kind] += 1
        track = ET.SubElement(annotations, "track", {"label": label})
        for t in frames:
            occlusion = footage.occlusion[agent.agent_id][t]
            box = _box_element(track, t, footage.boxes[agent.agent_id][t], int(occlusion > 0))
            _attribute(box, "id", track_id)
            _attribute(box, "old_id", old_id)
            if kind == "beh":
                _attribute(box, "look", "looking" if agent.looking[t] else "not-looking")
                _attribute(box, "reaction", "__undefined__")
                _attribute(box, "action", "walking" if agent.walking[t] else "standing")
                _attribute(box, "cross", "crossing" if agent.cross[t] else "not-crossing")
                _attribute(box, "hand_gesture", "other" if agent.gesture[t] else "__undefined__")
            _attribute(box, "occlusion", OCCLUSION_WORDS[occlusion])
            if kind == "beh":
                _attribute(box, "nod", "nodding" if agent.nodding[t] else "__undefined__")
        if kind != "people":  # JAAD's appearance files leave group boxes out; a bystander's id there is
            # not its main file's id (as in JAAD), so only (label, old_id) joins it
            appearance_id = track_id if kind == "beh" else f"0_{number}_{900 + counts['ped']}"
            _appearance_track(appearance_root, appearance_id, label, old_id, agent, number, frames)
        if kind != "beh":
            continue
        crossing_frames = [t for t in frames if agent.cross[t]]
        stats["behaviour_frames"] += len(frames)
        stats["crossing_frames"] += len(crossing_frames)
        stats["crossing_tracks"] += int(bool(crossing_frames))
        stats["tracks"][track_id] = {"agent": agent.agent_id, "role": agent.role, "frames": len(frames),
                                     "crossing_frames": len(crossing_frames)}
        candidate = agent.role == "candidate"
        crossing = 1 if crossing_frames else (0 if candidate else -1)
        ET.SubElement(attributes_root, "pedestrian", {
            "age": agent.age, "crossing": str(crossing),
            "crossing_point": str(agent.onset_frame if agent.onset_frame in frames else -1),
            "decision_point": str(agent.decision_frame if agent.decision_frame in frames else -1),
            "designated": "D" if candidate else "ND", "gender": agent.gender, "group_size": "1", "id": track_id,
            "intersection": "yes", "motion_direction": "LAT" if candidate else "LONG", "num_lanes": "2",
            "old_id": old_id, "signalized": "S", "traffic_direction": "TW",
        })
    _write_xml(root / "annotations" / f"{video_id}.xml", annotations)
    _write_xml(root / "annotations_attributes" / f"{video_id}_attributes.xml", attributes_root)
    _write_xml(root / "annotations_appearance" / f"{video_id}_appearance.xml", appearance_root)
    _write_jaad_frame_context(root, video_id, scene, footage)
    return {"n_frames": scene.n_frames, "light_plan": scene.light_plan, "track_counts": counts, **stats}


def _write_jaad_frame_context(root: Path, video_id: str, scene: Scene, footage: Footage) -> None:
    """A synthetic JAAD video's traffic and vehicle files: one record per frame, as JAAD writes them."""
    traffic = ET.Element("traffic_scene")
    ET.SubElement(traffic, "road_type").text = "street"
    light_id, crosswalk_id = _static_id(scene, "traffic_light"), _static_id(scene, "crosswalk")
    sign_id = _static_id(scene, "sign")
    for t in range(scene.n_frames):
        light_seen = t in footage.boxes.get(light_id, {})
        ET.SubElement(traffic, "frame", {
            "id": str(t),
            "ped_crossing": str(int(t in footage.boxes.get(crosswalk_id, {}))),
            "ped_sign": str(int(sign_id is not None and t in footage.boxes.get(sign_id, {}))),
            "stop_sign": "0",
            "traffic_light": str(scene.light[t]) if light_seen else "n/a",
        })
    _write_xml(root / "annotations_traffic" / f"{video_id}_traffic.xml", traffic)
    vehicle = ET.Element("vehicle_info")
    for t in range(scene.n_frames):
        ET.SubElement(vehicle, "frame", {"action": _ego_action(scene, t), "id": str(t)})
    _write_xml(root / "annotations_vehicle" / f"{video_id}_vehicle.xml", vehicle)


def _static_id(scene: Scene, kind: str) -> int | None:
    return next((a.agent_id for a in scene.agents if a.kind == kind), None)


# ------------------------------------------------------------------------------------ PIE


PIE_SETS = ("set01", "set05", "set03", "set02", "set04", "set06")
PIE_LABELS = {
    "pedestrian": ["@text=id:", "~select=occlusion:none,part,full", "~select=action:standing,walking",
                   "~select=gesture:__undefined__,hand_ack,hand_yield,hand_rightofway,nod,other",
                   "~select=look:not-looking,looking", "~select=cross:not-crossing,crossing,crossing-irrelevant"],
    "vehicle": ["@text=id:", "~select=type:car,truck,bus,train,bicycle,bike"],
    "traffic_light": ["@text=id:", "~select=type:regular,transit,pedestrian",
                      "~select=state:__undefined__,red,yellow,green"],
    "sign": ["@text=id:",
             "~select=type:ped_blue,ped_yellow,ped_white,ped_text,stop_sign,bus_stop,train_stop,construction,other"],
    "crosswalk": ["@text=id:"],
    "transit_station": ["@text=id:"],
}


def write_pie(root: Path, scenes: list[Scene], videos: bool = True) -> dict:
    """Write a PIE root (sets cycle set01, set05, set03, ...); returns the per-video report."""
    report: dict = {}
    per_set: dict[str, int] = {}
    for index, scene in enumerate(scenes):
        set_id = PIE_SETS[index % len(PIE_SETS)]
        per_set[set_id] = per_set.get(set_id, 0) + 1
        video = f"video_{per_set[set_id]:04d}"
        clip = root / "PIE_clips" / set_id / f"{video}.mp4" if videos else None
        footage = film(scene, "front", clip)
        report[f"{set_id}_{video}"] = _write_pie_video(root, set_id, video, scene, footage)
    return report


def _runs(frames: list[int]) -> list[list[int]]:
    runs: list[list[int]] = []
    for t in frames:
        if runs and t == runs[-1][-1] + 1:
            runs[-1].append(t)
        else:
            runs.append([t])
    return runs


def _pie_track(annotations: ET.Element, label: str, track_id: str, boxes: dict[int, tuple],
               n_frames: int, per_box: Callable[[ET.Element, int], None], occluded: Callable[[int], int]) -> None:
    track = ET.SubElement(annotations, "track", {"label": label})
    for run in _runs(sorted(boxes)):
        for t in run:
            box = _box_element(track, t, boxes[t], occluded(t))
            _attribute(box, "id", track_id)
            per_box(box, t)
        if run[-1] + 1 < n_frames:
            box = _box_element(track, run[-1] + 1, boxes[run[-1]], occluded(run[-1]), outside=1)
            _attribute(box, "id", track_id)
            per_box(box, run[-1])


def _write_pie_video(root: Path, set_id: str, video: str, scene: Scene, footage: Footage) -> dict:
    set_number, video_number = int(set_id[3:]), int(video[6:])
    annotations = ET.Element("annotations")
    ET.SubElement(annotations, "version").text = "1.1"
    _meta(annotations, video_number, video, scene, PIE_LABELS, None)
    attributes_root = ET.Element("ped_attributes")
    stats = {"pedestrian_tracks": 0, "pedestrian_boxes": 0, "crossing_boxes": 0, "objects": {}, "tracks": {}}
    serial = 0
    suffixes = load_manifest("pie")["object_id_suffixes"]
    for agent in scene.agents:
        boxes = footage.boxes.get(agent.agent_id, {})
        if len(boxes) < 2 or agent.kind == "group":
            continue
        serial += 1
        occlusion = footage.occlusion[agent.agent_id]
        if agent.kind == "pedestrian":
            track_id = f"{set_number}_{video_number}_{serial}"
            irrelevant = agent.role == "bystander"

            def pedestrian_box(box: ET.Element, t: int, agent: Agent = agent, irrelevant: bool = irrelevant,
                               occlusion: dict[int, int] = occlusion) -> None:
                _attribute(box, "occlusion", OCCLUSION_WORDS[occlusion[t]])
                _attribute(box, "action", "walking" if agent.walking[t] else "standing")
                gesture = "hand_ack" if agent.gesture[t] else "nod" if agent.nodding[t] else "__undefined__"
                _attribute(box, "gesture", gesture)
                _attribute(box, "look", "looking" if agent.looking[t] else "not-looking")
                cross = "crossing-irrelevant" if irrelevant else "crossing" if agent.cross[t] else "not-crossing"
                _attribute(box, "cross", cross)

            _pie_track(annotations, "pedestrian", track_id, boxes, scene.n_frames, pedestrian_box,
                       lambda t, occlusion=occlusion: int(occlusion[t] > 0))
            frames = sorted(boxes)
            crossing_frames = [t for t in frames if agent.cross[t]]
            first, last = frames[0], frames[-1]
            critical = agent.decision_frame if first <= agent.decision_frame <= last else max(first, last - 3)
            crossing_point = agent.onset_frame if agent.onset_frame in boxes else max(first, last - 3)
            crossing = 1 if crossing_frames else (-1 if irrelevant else 0)
            ET.SubElement(attributes_root, "pedestrian", {
                "age": "adult" if agent.age == "young" else agent.age, "crossing": str(crossing),
                "crossing_point": str(crossing_point), "critical_point": str(critical),
                "exp_start_point": str(first), "gender": agent.gender, "id": track_id,
                "intention_prob": f"{agent.intention:.4f}", "intersection": "four-way", "num_lanes": "2",
                "signalized": "CS", "traffic_direction": "TW",
            })
            stats["pedestrian_tracks"] += 1
            stats["pedestrian_boxes"] += len(frames)
            stats["crossing_boxes"] += len(crossing_frames)
            stats["tracks"][track_id] = {"agent": agent.agent_id, "role": agent.role, "frames": len(frames),
                                         "crossing_frames": len(crossing_frames)}
            continue
        track_id = f"{set_number}_{video_number}_{serial}{suffixes[agent.kind]}"

        def object_box(box: ET.Element, t: int, agent: Agent = agent) -> None:
            if agent.kind in ("vehicle", "traffic_light", "sign"):
                _attribute(box, "type", agent.subtype)
            if agent.kind == "traffic_light":
                _attribute(box, "state", str(scene.light[t]))

        _pie_track(annotations, agent.kind, track_id, boxes, scene.n_frames, object_box,
                   lambda t, occlusion=occlusion: int(occlusion[t] > 0))
        stats["objects"][agent.kind] = stats["objects"].get(agent.kind, 0) + 1
    _write_xml(root / "annotations" / set_id / f"{video}_annt.xml", annotations)
    _write_xml(root / "annotations_attributes" / set_id / f"{video}_attributes.xml", attributes_root)
    _write_xml(root / "annotations_vehicle" / set_id / f"{video}_obd.xml", _obd(scene))
    stats["n_frames"] = scene.n_frames
    stats["light_plan"] = scene.light_plan
    return stats


def _obd(scene: Scene) -> ET.Element:
    element = ET.Element("vehicle_info")
    heading = 90.0
    yaw_rate = np.gradient(scene.ego_yaw) * scene.fps
    for t in range(scene.n_frames):
        speed_kmh = scene.ego_speed[t] * 3.6
        yaw = heading + float(np.degrees(scene.ego_yaw[t]))
        ET.SubElement(element, "frame", {
            "GPS_speed": f"{speed_kmh + 0.2 * np.sin(t * 0.37):.2f}", "OBD_speed": f"{speed_kmh:.1f}",
            "accX": f"{scene.ego_acceleration[t]:.3f}", "accY": f"{0.02 * np.sin(t * 0.11):.3f}", "accZ": "9.810",
            "gyroX": "0.000", "gyroY": "0.000", "gyroZ": f"{yaw_rate[t]:.4f}",
            "heading_angle": f"{yaw:.3f}", "id": str(t),
            "latitude": f"{43.7735 + scene.ego_z[t] / 111111.0:.7f}", "longitude": "-79.5019000",
            "pitch": "0.000", "roll": "0.000", "yaw": f"{yaw:.3f}",
        })
    return element
