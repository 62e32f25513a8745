"""The synthetic JAAD writer's appearance files: JAAD's format, a walking agent facing where it walks, the
other flags fixed per agent, and every file written before them unchanged."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from stipgraph.cache.schema import APPEARANCE_FIELDS, ORIENTATION_FIELDS
from stipgraph.datasets import jaad, jaad_appearance
from stipgraph.datasets.synth import generate, read_report
from stipgraph.datasets.synth.generate import DEFAULTS, scene_seed
from stipgraph.datasets.synth.scene import Agent, facing, simulate_scene


def walker(steps: list[tuple[float, float]], x0: float = 2.0) -> Agent:
    position = np.zeros((len(steps) + 1, 3))
    position[0] = (x0, 0.0, 10.0)
    for t, (dx, dz) in enumerate(steps, 1):
        position[t] = position[t - 1] + (dx, 0.0, dz)
    return Agent(agent_id=0, kind="pedestrian", role="walker", size=(0.5, 1.7, 0.35), position=position)


def test_facing_follows_the_direction_of_motion_and_a_standing_agent_keeps_it() -> None:
    agent = walker([(0, 0), (-0.05, 0.01), (0, 0), (0.05, 0), (0, -0.05), (0.01, 0.05), (0, 0)])
    assert facing(agent) == ["left", "left", "left", "right", "front", "back", "back", "back"]
    assert facing(walker([(0, 0)] * 3, x0=-2.0)) == ["right"] * 4  # never walked: faces the road


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return generate("jaad", tmp_path_factory.mktemp("synth") / "jaad", videos=4, frames=60, write_videos=False)


def test_files_are_in_jaads_format_and_read_by_the_fast_path(root: Path) -> None:
    for video_id in jaad.list_videos(root):
        path = jaad_appearance.appearance_path(root, video_id)
        data = path.read_bytes()
        assert data.startswith(b"<pedestrian_appearance") and b"\n" not in data
        assert jaad_appearance._fast_tracks(data) is not None or data == b"<pedestrian_appearance />"
        labels = {track.get("label") for track in ET.fromstring(data).findall("track")}
        assert labels <= {"pedestrian", "ped"}


def test_pose_is_the_agents_facing_and_the_rest_is_fixed_per_agent(root: Path) -> None:
    report = read_report(root)
    fps, _, width, height = DEFAULTS["jaad"]
    checked = 0
    for index, video_id in enumerate(jaad.list_videos(root)):
        scene = simulate_scene(scene_seed(0, index, "jaad"), 60, fps, width, height)
        agents = {agent.agent_id: agent for agent in scene.agents}
        video = jaad.read_video(root, video_id)
        for track in video.tracks:
            if track.kind == "people":
                assert track.appearance == {}
                continue
            assert all((track.appearance[name] >= 0).all() for name in ORIENTATION_FIELDS + APPEARANCE_FIELDS)
            for name in APPEARANCE_FIELDS:
                assert len(set(track.appearance[name].tolist())) == 1, (video_id, track.track_id, name)
            if track.kind != "beh":
                continue
            pose = facing(agents[report["per_video"][video_id]["tracks"][track.track_id]["agent"]])
            expected = [[int(pose[t] == name[5:]) for name in ORIENTATION_FIELDS] for t in track.frames]
            assert np.stack([track.appearance[n] for n in ORIENTATION_FIELDS], axis=1).tolist() == expected
            checked += 1
    assert checked >= 4


def test_bystanders_have_ids_of_their_own_in_the_appearance_file(root: Path) -> None:
    mismatched = 0
    for video_id in jaad.list_videos(root):
        main_ids = {track.track_id for track in jaad.read_video(root, video_id).tracks}
        for track in ET.parse(jaad_appearance.appearance_path(root, video_id)).getroot().findall("track"):
            mismatched += track.get("label") == "ped" and track.get("id") not in main_ids
    assert mismatched > 0
