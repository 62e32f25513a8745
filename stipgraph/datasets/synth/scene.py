"""A seed -> a simulated street `Scene`: ego car, traffic light, cars and pedestrians over time (`render`
draws its camera views).

The world is metric: x to the right of the ego lane direction, y up, z forward along the road.
A two-lane road (x in [-3.5, 3.5]; the ego drives at x = 1.75, oncoming cars at x = -1.75) has
sidewalks and buildings on both sides, and a zebra crosswalk at z in [zc, zc + 3] controlled by
one traffic light. The ego starts at z = 0 (or, in half of the videos, waiting at its stop line
7 m before the crosswalk) and obeys the light, so the camera view scrolls and zooms as it drives.

The planted crossing rule (what a model can learn):
  Only pedestrians waiting at the crosswalk ("candidates") ever cross. A candidate decides at
  the first frame t, on or after its arrival at the curb, where
    (1) the traffic light is red for cars, and
    (2) no moving vehicle (speed > 1 m/s; the ego counts) is within 8 m of the crosswalk band.
  That frame is its decision point; the decision is final. It steps onto the road a fixed
  per-pedestrian reaction delay (0.1-0.35 s) later (its crossing point) and is labelled crossing
  from then until it passes the far curb. Everyone else (walkers along the sidewalk, bystanders, groups) never crosses.
  Vehicles stop at red when they can brake in time (else they run it, which is what keeps
  candidates waiting) and always yield to a pedestrian on the crosswalk.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

ROAD_HALF_WIDTH = 3.5  # metres; curbs at x = +-3.5
SIDEWALK_WIDTH = 3.0
CROSSWALK_DEPTH = 3.0  # metres along z
CAMERA_HEIGHT = 1.4
NEAR_PLANE = 0.3  # metres in front of the camera
PIXEL_LIMIT = 2e6  # projected coordinates stay far below this for scenes of this size
EGO_LANE_X = 1.75
ONCOMING_LANE_X = -1.75
EGO_STOP_GAP = 7.0  # the ego's stop line lies this far before the crosswalk
ONCOMING_STOP_GAP = 5.0
NEAR_VEHICLE_METRES = 8.0  # rule (2)
MOVING_SPEED = 1.0  # m/s; slower counts as stopped (rule 2)
COMFORT_DECELERATION = 3.0  # m/s^2
HARD_DECELERATION = 5.0  # beyond this a vehicle runs the red light
ACCELERATION = 2.0
FOCAL_RATIO = 0.6  # focal length in image widths
HORIZON_RATIO = 0.42  # horizon row in image heights
SIDE_YAW = 2.0 * math.atan(0.5 / FOCAL_RATIO)  # side cameras tile the front field of view
VIEW_YAWS = {"front": 0.0, "left": -SIDE_YAW, "right": SIDE_YAW}

LIGHT_PLANS = ("green_to_red", "red", "red_to_green", "green")
LIGHT_PLAN_PROBABILITIES = (0.35, 0.35, 0.15, 0.15)
EGO_WAITING_PROBABILITY = 0.5  # the video starts with the ego standing at the stop line

# Mapillary Vistas instance classes (STIP's instance files index their lists by these ids).
CLASS_PERSON = 4
CLASS_CROSSWALK_ZEBRA = 8
CLASS_TRAFFIC_LIGHT = 24
CLASS_SIGN_FRONT = 26
CLASS_BUS = 30
CLASS_CAR = 31
CLASS_TRUCK = 36
VEHICLE_TYPES = {  # subtype: (width, height, length, Mapillary class, probability)
    "car": (1.8, 1.5, 4.4, CLASS_CAR, 0.8),
    "bus": (2.5, 3.1, 11.0, CLASS_BUS, 0.1),
    "truck": (2.4, 2.9, 7.5, CLASS_TRUCK, 0.1),
}

SKIN = (120, 150, 190)


@dataclass
class Agent:
    """One simulated object; per-frame arrays have one entry per video frame."""

    agent_id: int
    kind: str  # pedestrian, group, vehicle, traffic_light, sign, crosswalk, transit_station
    role: str  # pedestrians: candidate, walker, bystander, group; vehicles: oncoming
    size: tuple[float, float, float]  # width (x), height (y), length (z) in metres
    position: np.ndarray  # (T, 3) centre of the footprint (x, base height y, z)
    class_id: int = 0  # Mapillary instance class, 0 when none
    subtype: str = ""
    colors: tuple = ()
    speed: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (T,) m/s
    cross: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int8))  # (T,) 1 crossing
    walking: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int8))  # (T,)
    looking: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int8))  # (T,)
    gesture: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int8))  # (T,)
    nodding: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int8))  # (T,)
    heading_x: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))  # (T,) walks along x
    gait: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (T,) gait phase, radians
    decision_frame: int = -1
    onset_frame: int = -1
    arrival_frame: int = 0
    side: int = 1  # pedestrians: +1 right sidewalk, -1 left at the start
    members: tuple = ()  # groups: (dx, dz, height) per member
    age: str = "adult"
    gender: str = "female"
    intention: float = 0.0  # probability a human would assign to "will cross"


@dataclass
class Scene:
    """One simulated video: ego motion, traffic light plan, agents, scenery."""

    n_frames: int
    fps: float
    width: int
    height: int
    crosswalk_z: float
    light_plan: str
    light: np.ndarray  # (T,) str: red or green, for cars
    ego_x: np.ndarray  # (T,)
    ego_z: np.ndarray  # (T,)
    ego_speed: np.ndarray  # (T,) m/s
    ego_acceleration: np.ndarray  # (T,) m/s^2
    ego_yaw: np.ndarray  # (T,) radians, small sway
    moving_vehicle_near: np.ndarray  # (T,) bool: rule (2) violated
    agents: list[Agent]
    buildings: np.ndarray  # (B, 6): x0, x1, z0, z1, height, colour index
    building_colors: np.ndarray  # (B, 3) uint8
    weather: str
    sky: tuple[int, int, int]

    def rule_allows_crossing(self) -> np.ndarray:
        """(T,) bool: the planted rule's condition (red for cars, no moving vehicle near)."""
        return (self.light == "red") & ~self.moving_vehicle_near


def _color(rng: np.random.Generator, low: int = 30, high: int = 230) -> tuple[int, int, int]:
    return tuple(int(v) for v in rng.integers(low, high, size=3))


def _light_states(rng: np.random.Generator, plan: str, n_frames: int) -> np.ndarray:
    states = np.full(n_frames, "green", dtype="<U5")
    if plan == "red":
        states[:] = "red"
    elif plan == "green_to_red":
        states[int(rng.uniform(0.1, 0.4) * n_frames):] = "red"
    elif plan == "red_to_green":
        states[: int(rng.uniform(0.55, 0.85) * n_frames)] = "red"
    return states


@dataclass
class _Driver:
    """Longitudinal state of one vehicle along its direction of travel."""

    direction: int  # +1 drives towards +z, -1 towards -z
    front: float  # progress of the front bumper: direction * z_front
    speed: float
    cruise: float
    length: float
    stop_line: float  # progress of the stop line
    state: str = "free"  # free, stopping, running

    def extent_z(self) -> tuple[float, float]:
        z_front = self.direction * self.front
        z_rear = z_front - self.direction * self.length
        return min(z_front, z_rear), max(z_front, z_rear)


def _target_speed(driver: _Driver, light: str, occupied: bool, leader_rear: float | None) -> float:
    gap = driver.stop_line - driver.front
    if light == "red":
        if driver.state == "free":
            if gap <= 0 or driver.speed**2 / (2 * gap) > HARD_DECELERATION:
                driver.state = "running"
            else:
                driver.state = "stopping"
    else:
        driver.state = "free"
    target = driver.cruise
    if driver.state == "stopping" or (occupied and gap > 0):
        target = min(target, math.sqrt(2 * COMFORT_DECELERATION * max(gap - 0.3, 0.0)))
    if leader_rear is not None:
        target = min(target, math.sqrt(2 * COMFORT_DECELERATION * max(leader_rear - driver.front - 2.5, 0.0)))
    return target


def _step(driver: _Driver, target: float, dt: float) -> None:
    acceleration = float(np.clip((target - driver.speed) / 0.4, -7.0, ACCELERATION))
    driver.speed = max(0.0, driver.speed + acceleration * dt)
    driver.front += driver.speed * dt


def _near_crosswalk(extent: tuple[float, float], zc: float) -> bool:
    z_min, z_max = extent
    gap = max(0.0, z_min - (zc + CROSSWALK_DEPTH), zc - z_max)
    return gap < NEAR_VEHICLE_METRES


def _look_schedule(rng: np.random.Generator, n_frames: int, fps: float, probability: float) -> np.ndarray:
    block = max(1, int(round(0.5 * fps)))
    blocks = rng.random(n_frames // block + 1) < probability
    return np.repeat(blocks, block)[:n_frames].astype(np.int8)


def _pedestrian(rng: np.random.Generator, agent_id: int, role: str, n_frames: int, fps: float) -> Agent:
    child = rng.random() < 0.06
    height = float(rng.uniform(1.1, 1.3) if child else rng.uniform(1.55, 1.9))
    side = int(rng.choice([-1, 1]))
    agent = Agent(
        agent_id=agent_id,
        kind="pedestrian",
        role=role,
        size=(0.5, height, 0.35),
        position=np.zeros((n_frames, 3)),
        class_id=CLASS_PERSON,
        colors=(_color(rng), _color(rng, 20, 150)),
        side=side,
        age="child" if child else str(rng.choice(["adult", "adult", "adult", "senior", "young"])),
        gender=str(rng.choice(["female", "male"])),
    )
    agent.looking = _look_schedule(rng, n_frames, fps, 0.5 if role == "candidate" else 0.15)
    return agent


def _candidate_plan(agent: Agent, rng: np.random.Generator, scene_zc: float, fps: float) -> dict:
    """Draw where a candidate waits, how it arrives, its walking speed and reaction delay."""
    walk = float(rng.uniform(1.2, 1.7))
    wait_x = agent.side * (ROAD_HALF_WIDTH + 0.3 + rng.uniform(0.0, 0.6))
    wait_z = scene_zc + rng.uniform(0.4, CROSSWALK_DEPTH - 0.4)
    approach = int(rng.choice([-1, 1]))  # direction along z while arriving and after crossing
    arrival_seconds = float(rng.uniform(0.4, 2.0)) if rng.random() < 0.5 else 0.0
    agent.arrival_frame = int(round(arrival_seconds * fps))
    delay = int(round(rng.uniform(0.1, 0.35) * fps))
    gestures = rng.random() < 0.25
    nods = rng.random() < 0.15
    return {
        "walk": walk,
        "x": wait_x,
        "z": wait_z - approach * walk * arrival_seconds,
        "wait_z": wait_z,
        "approach": approach,
        "delay": delay,
        "gestures": gestures,
        "nods": nods,
        "phase": float(rng.uniform(0, 2 * math.pi)),
        "done": False,
    }


def _fixed_agents(rng: np.random.Generator, n_frames: int, zc: float) -> list[Agent]:
    """The scene's fixed agents: the crosswalk, the traffic light, maybe a pedestrian sign and a transit station."""
    agents: list[Agent] = []
    crosswalk = Agent(len(agents), "crosswalk", "", (2 * ROAD_HALF_WIDTH, 0.0, CROSSWALK_DEPTH),
                      np.tile([0.0, 0.0, zc + CROSSWALK_DEPTH / 2], (n_frames, 1)), CLASS_CROSSWALK_ZEBRA)
    agents.append(crosswalk)
    light_agent = Agent(len(agents), "traffic_light", "", (0.4, 1.0, 0.3),
                        np.tile([2.2, 4.3, zc + CROSSWALK_DEPTH + 0.5], (n_frames, 1)), CLASS_TRAFFIC_LIGHT,
                        subtype="regular")
    agents.append(light_agent)
    if rng.random() < 0.6:
        agents.append(Agent(len(agents), "sign", "", (0.6, 0.6, 0.05),
                            np.tile([ROAD_HALF_WIDTH + 0.8, 2.0, zc - 2.5], (n_frames, 1)), CLASS_SIGN_FRONT,
                            subtype="ped_blue"))
    if rng.random() < 0.4:
        agents.append(Agent(len(agents), "transit_station", "", (1.2, 2.5, 3.5),
                            np.tile([ROAD_HALF_WIDTH + 2.3, 0.0, zc + rng.uniform(10.0, 20.0)], (n_frames, 1)),
                            0, colors=((200, 190, 150),)))
    return agents


def _traffic(
    rng: np.random.Generator, n_frames: int, zc: float, agents: list[Agent]
) -> tuple[_Driver, list[tuple[Agent, _Driver]]]:
    """The ego's driver (waiting at its stop line or cruising) and 0-3 oncoming vehicles, appended to `agents`."""
    cruise = float(rng.uniform(7.0, 12.0))
    if rng.random() < EGO_WAITING_PROBABILITY:
        ego = _Driver(1, zc - EGO_STOP_GAP - float(rng.uniform(0.3, 3.0)), 0.0, cruise, 4.5, zc - EGO_STOP_GAP)
    else:
        ego = _Driver(1, 0.0, cruise, cruise, 4.5, zc - EGO_STOP_GAP)
    drivers: list[tuple[Agent, _Driver]] = []
    front_z = zc + float(rng.uniform(-10.0, 25.0))
    for _ in range(int(rng.integers(0, 4))):
        names = list(VEHICLE_TYPES)
        subtype = str(rng.choice(names, p=[VEHICLE_TYPES[n][4] for n in names]))
        w, h, length, class_id, _ = VEHICLE_TYPES[subtype]
        speed = float(rng.uniform(8.0, 13.0))
        agent = Agent(len(agents), "vehicle", "oncoming", (w, h, length), np.zeros((n_frames, 3)), class_id,
                      subtype=subtype, colors=(_color(rng), (60, 50, 40)))
        agent.speed = np.zeros(n_frames)
        agents.append(agent)
        drivers.append((agent, _Driver(-1, -front_z, speed, speed, length,
                                        -(zc + CROSSWALK_DEPTH + ONCOMING_STOP_GAP))))
        front_z += length + float(rng.uniform(10.0, 30.0))
    return ego, drivers


def _people(
    rng: np.random.Generator, n_frames: int, fps: float, zc: float, agents: list[Agent]
) -> tuple[list[Agent], dict[int, dict], list[tuple[Agent, dict]]]:
    """Candidates and their plans, walkers and bystanders with their motion, and maybe a group, appended to `agents`."""
    candidates = [_pedestrian(rng, len(agents) + i, "candidate", n_frames, fps) for i in range(int(rng.integers(2, 5)))]
    agents.extend(candidates)
    plans = {a.agent_id: _candidate_plan(a, rng, zc, fps) for a in candidates}
    others: list[tuple[Agent, dict]] = []
    for role, count in (("walker", int(rng.integers(0, 2))), ("bystander", int(rng.integers(1, 3)))):
        for _ in range(count):
            agent = _pedestrian(rng, len(agents), role, n_frames, fps)
            agents.append(agent)
            along = int(rng.choice([-1, 1]))
            z0 = zc + CROSSWALK_DEPTH / 2 + along * float(rng.uniform(9.0, 35.0))
            moving = role == "walker" or rng.random() < 0.5
            others.append((agent, {
                "x": agent.side * (ROAD_HALF_WIDTH + rng.uniform(0.8, 2.5)),
                "z": z0, "v": along * float(rng.uniform(1.0, 1.6)) if moving else 0.0,
                "phase": float(rng.uniform(0, 2 * math.pi)),
            }))
    if rng.random() < 0.4:
        size = int(rng.integers(2, 4))
        members = tuple((0.6 * i - 0.3 * (size - 1), float(rng.uniform(-0.3, 0.3)), float(rng.uniform(1.5, 1.85)))
                        for i in range(size))
        side = int(rng.choice([-1, 1]))
        along = int(rng.choice([-1, 1]))
        group = Agent(len(agents), "group", "group", (0.6 * size, max(m[2] for m in members), 0.9),
                      np.tile([side * (ROAD_HALF_WIDTH + 1.6), 0.0,
                               zc + CROSSWALK_DEPTH / 2 + along * float(rng.uniform(8.0, 25.0))], (n_frames, 1)),
                      CLASS_PERSON, colors=tuple(_color(rng) for _ in members), members=members, side=side)
        agents.append(group)
    return candidates, plans, others


def _zero_behaviour(agents: Sequence[Agent], n_frames: int) -> None:
    """Give every pedestrian and group all-zero per-frame behaviour and motion arrays (a drawn look schedule stays)."""
    for agent in agents:
        if agent.kind in ("pedestrian", "group"):
            for name in ("cross", "walking", "gesture", "nodding"):
                setattr(agent, name, np.zeros(n_frames, np.int8))
            if len(agent.looking) == 0:
                agent.looking = np.zeros(n_frames, np.int8)
            agent.heading_x = np.zeros(n_frames, bool)
            agent.gait = np.zeros(n_frames)
            agent.speed = np.zeros(n_frames)


def _place_vehicles(ego: _Driver, drivers: Sequence[tuple[Agent, _Driver]], t: int, zc: float) -> bool:
    """Record the oncoming vehicles' frame-`t` positions and speeds; whether any vehicle moves near the crosswalk."""
    moving_near = ego.speed > MOVING_SPEED and _near_crosswalk((ego.front - 3.5, ego.front + 1.0), zc)
    for agent, driver in drivers:
        z_min, z_max = driver.extent_z()
        agent.position[t] = (ONCOMING_LANE_X, 0.0, (z_min + z_max) / 2)
        agent.speed[t] = driver.speed
        moving_near |= driver.speed > MOVING_SPEED and _near_crosswalk((z_min, z_max), zc)
    return moving_near


def _step_candidate(agent: Agent, state: dict, t: int, allowed: bool, dt: float, fps: float) -> None:
    """Frame `t` of one candidate: decide when the rule allows, arrive, wait or cross; its behaviour flags."""
    if t >= agent.arrival_frame and agent.decision_frame < 0 and allowed:
        agent.decision_frame = t
        agent.onset_frame = t + state["delay"]
    moving_z = moving_x = 0.0
    if t < agent.arrival_frame:
        moving_z = state["approach"] * state["walk"]
        state["z"] = state["wait_z"] - state["approach"] * state["walk"] * (agent.arrival_frame - t) * dt
    elif 0 <= agent.onset_frame <= t and not state["done"]:
        moving_x = -agent.side * state["walk"]
        if agent.side * state["x"] < -(ROAD_HALF_WIDTH + 0.3):
            state["done"] = True
    if state["done"]:
        moving_z, moving_x = state["approach"] * state["walk"], 0.0
    agent.position[t] = (state["x"], 0.0, state["z"])
    agent.cross[t] = int(0 <= agent.onset_frame <= t and not state["done"])
    agent.walking[t] = int(moving_x != 0.0 or moving_z != 0.0)
    agent.heading_x[t] = moving_x != 0.0
    agent.speed[t] = abs(moving_x) + abs(moving_z)
    state["phase"] += agent.speed[t] * dt / 0.35
    agent.gait[t] = state["phase"]
    if agent.decision_frame >= 0:
        if agent.decision_frame - 0.5 * fps <= t <= agent.onset_frame:
            agent.looking[t] = 1
        if state["gestures"] and abs(t - agent.onset_frame) <= 0.3 * fps:
            agent.gesture[t] = 1
        if state["nods"] and agent.onset_frame - 0.2 * fps <= t <= agent.onset_frame:
            agent.nodding[t] = 1
    state["x"] += moving_x * dt
    state["z"] += moving_z * dt


def _step_other(agent: Agent, state: dict, t: int, dt: float) -> None:
    """Frame `t` of one walker or bystander: its position, then a step along the sidewalk."""
    agent.position[t] = (state["x"], 0.0, state["z"])
    agent.walking[t] = int(state["v"] != 0.0)
    agent.speed[t] = abs(state["v"])
    state["phase"] += abs(state["v"]) * dt / 0.35
    agent.gait[t] = state["phase"]
    state["z"] += state["v"] * dt


def _drive(ego: _Driver, drivers: Sequence[tuple[Agent, _Driver]], light: str, occupied: bool, dt: float) -> None:
    """Advance the ego and the oncoming vehicles one frame; each oncoming one keeps its gap to the one ahead."""
    _step(ego, _target_speed(ego, light, occupied, None), dt)
    ordered = sorted(drivers, key=lambda item: -item[1].front)
    for index, (_, driver) in enumerate(ordered):
        leader = None
        if index > 0:
            ahead = ordered[index - 1][1]
            leader = ahead.front - ahead.length
        _step(driver, _target_speed(driver, light, occupied, leader), dt)


def _draw_intentions(
    rng: np.random.Generator, candidates: Sequence[Agent], others: Sequence[tuple[Agent, dict]], n_frames: int
) -> None:
    """The probability a human would give each pedestrian's crossing: high for those who cross, low for the rest."""
    for agent in candidates:
        crosses = 0 <= agent.onset_frame < n_frames
        agent.intention = float(rng.uniform(0.75, 1.0) if crosses else rng.uniform(0.55, 0.9))
    for agent, _ in others:
        agent.intention = float(rng.uniform(0.0, 0.3) if agent.role == "walker" else rng.uniform(0.0, 0.2))


def simulate_scene(
    rng: np.random.Generator, n_frames: int, fps: float, width: int, height: int
) -> Scene:
    """Simulate one video of `n_frames` frames at `fps`; all randomness comes from `rng`."""
    if n_frames < 2:
        raise ValueError("a synthetic video needs at least 2 frames")
    dt = 1.0 / fps
    zc = float(rng.uniform(22.0, 42.0))
    plan = str(rng.choice(LIGHT_PLANS, p=LIGHT_PLAN_PROBABILITIES))
    light = _light_states(rng, plan, n_frames)
    weather = str(rng.choice(["clear", "cloudy"]))
    sky = (235, 200, 150) if weather == "clear" else (190, 185, 180)

    agents = _fixed_agents(rng, n_frames, zc)
    ego, drivers = _traffic(rng, n_frames, zc, agents)
    candidates, plans, others = _people(rng, n_frames, fps, zc, agents)
    _zero_behaviour(agents, n_frames)

    ego_x = EGO_LANE_X + 0.05 * np.sin(np.arange(n_frames) * dt * 1.3 + rng.uniform(0, 6))
    ego_yaw = 0.006 * np.sin(np.arange(n_frames) * dt * 0.9 + rng.uniform(0, 6))
    ego_z = np.zeros(n_frames)
    ego_speed = np.zeros(n_frames)
    near = np.zeros(n_frames, bool)

    for t in range(n_frames):
        ego_z[t] = ego.front
        ego_speed[t] = ego.speed
        moving_near = _place_vehicles(ego, drivers, t, zc)
        near[t] = moving_near
        allowed = light[t] == "red" and not moving_near
        for agent in candidates:
            _step_candidate(agent, plans[agent.agent_id], t, allowed, dt, fps)
        for agent, state in others:
            _step_other(agent, state, t, dt)
        occupied = any(a.cross[t] for a in candidates)
        _drive(ego, drivers, str(light[t]), occupied, dt)

    _draw_intentions(rng, candidates, others, n_frames)
    ego_acceleration = np.gradient(ego_speed, dt)
    buildings, colors = _buildings(rng, zc)
    return Scene(
        n_frames=n_frames, fps=fps, width=width, height=height, crosswalk_z=zc, light_plan=plan, light=light,
        ego_x=ego_x, ego_z=ego_z, ego_speed=ego_speed, ego_acceleration=ego_acceleration, ego_yaw=ego_yaw,
        moving_vehicle_near=near, agents=agents, buildings=buildings, building_colors=colors,
        weather=weather, sky=sky,
    )


def facing(agent: Agent) -> list[str]:
    """Per frame, which way a pedestrian faces as the camera sees it: `right` or `left` while it walks
    mostly along +x or -x, `front` while it walks towards the camera (-z), `back` away from it; a
    standing one keeps its last, and one that has not walked yet faces the road (its curb's side)."""
    position = np.asarray(agent.position, dtype=np.float64)
    if len(position) < 2:
        return ["left" if position[0, 0] > 0 else "right"] * len(position)
    step = np.diff(position, axis=0)
    step = np.concatenate([step, step[-1:]])  # the motion during each frame; the last frame keeps the one before
    current = "left" if position[0, 0] > 0 else "right"
    result = []
    for dx, _, dz in step:
        if abs(dx) + abs(dz) > 1e-9:
            current = ("right" if dx > 0 else "left") if abs(dx) >= abs(dz) else ("front" if dz < 0 else "back")
        result.append(current)
    return result


def _buildings(rng: np.random.Generator, zc: float) -> tuple[np.ndarray, np.ndarray]:
    rows, colors = [], []
    for side in (-1, 1):
        z = -60.0
        inner = ROAD_HALF_WIDTH + SIDEWALK_WIDTH + 0.5
        while z < zc + 200.0:
            length = float(rng.uniform(8.0, 20.0))
            depth = float(rng.uniform(6.0, 10.0))
            x0, x1 = (inner, inner + depth) if side > 0 else (-inner - depth, -inner)
            rows.append((x0, x1, z, z + length, float(rng.uniform(5.0, 16.0)), len(colors)))
            colors.append(rng.integers(60, 200, size=3))
            z += length + float(rng.uniform(0.0, 4.0))
    return np.asarray(rows, dtype=np.float64), np.asarray(colors, dtype=np.uint8)
