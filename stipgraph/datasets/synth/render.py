"""A simulated `Scene` and a frame index -> one rendered camera view: pixels, instance ids, amodal boxes
and occlusion levels, drawn with OpenCV from a pinhole camera on the ego vehicle."""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from stipgraph.datasets.synth.scene import (
    CAMERA_HEIGHT,
    CROSSWALK_DEPTH,
    FOCAL_RATIO,
    HORIZON_RATIO,
    NEAR_PLANE,
    PIXEL_LIMIT,
    ROAD_HALF_WIDTH,
    SIDEWALK_WIDTH,
    SKIN,
    VIEW_YAWS,
    Agent,
    Scene,
)


@dataclass
class View:
    """One rendered camera frame: pixels, instance ids, amodal boxes and occlusion levels."""

    image: np.ndarray  # (H, W, 3) uint8 BGR
    instances: np.ndarray  # (H, W) uint16: agent_id + 1 of the visible object, 0 for none
    boxes: dict[int, tuple[float, float, float, float]]  # agent_id -> x1, y1, x2, y2 inside the image
    occlusion: dict[int, int]  # agent_id -> 0 none, 1 part (25-75 % hidden), 2 full
    member_boxes: dict[int, dict[int, tuple[float, float, float, float]]]  # group id -> member -> box


class _Camera:
    def __init__(self, scene: Scene, t: int, view: str):
        self.width, self.height = scene.width, scene.height
        self.focal = FOCAL_RATIO * scene.width
        self.cx, self.cy = scene.width / 2.0, HORIZON_RATIO * scene.height
        self.centre, self.flip = np.array([self.cx, self.cy]), np.array([1.0, -1.0])
        self.position = np.array([scene.ego_x[t], CAMERA_HEIGHT, scene.ego_z[t]])
        yaw = VIEW_YAWS[view] + scene.ego_yaw[t]
        c, s = math.cos(yaw), math.sin(yaw)
        self.rotation = np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])  # world -> camera axes

    def to_camera(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) world points -> camera coordinates (x right, y up, z forward)."""
        return (points - self.position) @ self.rotation.T

    def project(self, camera_points: np.ndarray) -> np.ndarray:
        """(..., 3) camera points in front of the camera -> (..., 2) pixels."""
        return camera_points[..., :2] * (self.focal / camera_points[..., 2:3]) * self.flip + self.centre

    def pixels(self, points: np.ndarray) -> np.ndarray:
        """Integer polygon for OpenCV (which clips to the image itself)."""
        if np.abs(points).max() > PIXEL_LIMIT:
            points = np.clip(points, -PIXEL_LIMIT, PIXEL_LIMIT)
        return np.round(points).astype(np.int32)


def _clip_near(polygon: np.ndarray) -> np.ndarray | None:
    inside = polygon[:, 2] >= NEAR_PLANE
    if inside.all():
        return polygon
    if not inside.any():
        return None
    out = []
    count = len(polygon)
    for i in range(count):
        a, b = polygon[i], polygon[(i + 1) % count]
        if inside[i]:
            out.append(a)
        if inside[i] != inside[(i + 1) % count]:
            s = (NEAR_PLANE - a[2]) / (b[2] - a[2])
            out.append(a + s * (b - a))
    return np.asarray(out) if len(out) >= 3 else None


def _box_corners(x0: float, x1: float, y0: float, y1: float, z0: float, z1: float) -> np.ndarray:
    return np.array([[x, y, z] for x in (x0, x1) for y in (y0, y1) for z in (z0, z1)], dtype=np.float64)


_BOX_EDGES = np.array([(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1])


def _silhouette(camera: _Camera, corners: np.ndarray) -> np.ndarray | None:
    """Projected outline points (K, 2) of a 3D box given by its 8 world corners."""
    cam = camera.to_camera(corners)
    front = cam[:, 2] >= NEAR_PLANE
    if front.all():
        return camera.project(cam)
    if not front.any():
        return None
    a, b = cam[_BOX_EDGES[:, 0]], cam[_BOX_EDGES[:, 1]]
    crossing = front[_BOX_EDGES[:, 0]] != front[_BOX_EDGES[:, 1]]
    share = (NEAR_PLANE - a[crossing, 2]) / (b[crossing, 2] - a[crossing, 2])
    cut = a[crossing] + share[:, None] * (b[crossing] - a[crossing])
    return camera.project(np.concatenate([cam[front], cut]))


def _polygon(camera: _Camera, world: np.ndarray) -> np.ndarray | None:
    clipped = _clip_near(camera.to_camera(world))
    return None if clipped is None else camera.project(clipped)


class _Canvas:
    def __init__(self, scene: Scene, camera: _Camera):
        self.image = np.empty((scene.height, scene.width, 3), np.uint8)
        self.image[:] = scene.sky
        self.instances = np.zeros((scene.height, scene.width), np.uint16)
        self.camera = camera
        self.own: dict[int, np.ndarray] = {}  # instance -> (H, W) uint8 silhouette drawn alone

    def fill(self, points: np.ndarray | None, color, instance: int = 0) -> None:
        """Fill the convex hull of `points` (K, 2); instance 0 marks scenery."""
        if points is None or len(points) < 3:
            return
        points = cv2.convexHull(points.astype(np.float32)).reshape(-1, 2).astype(np.float64)
        pixels = self.camera.pixels(points)
        cv2.fillPoly(self.image, [pixels], color)
        cv2.fillPoly(self.instances, [pixels], int(instance))
        if instance:
            if instance not in self.own:
                self.own[instance] = np.zeros(self.instances.shape, np.uint8)
            cv2.fillPoly(self.own[instance], [pixels], 1)

    def visible_fraction(self, instance: int) -> float:
        """Share of an object's own silhouette that nearer objects leave visible."""
        own = self.own.get(instance)
        area = int(np.count_nonzero(own)) if own is not None else 0
        if area == 0:
            return 1.0
        return int(np.count_nonzero(self.instances == instance)) / area


def _ground(canvas: _Canvas, scene: Scene, t: int) -> None:
    camera, ez = canvas.camera, scene.ego_z[t]
    far = ez + 400.0

    def quad(x0: float, x1: float, z0: float, z1: float, y: float = 0.0) -> np.ndarray:
        return np.array([[x0, y, z0], [x1, y, z0], [x1, y, z1], [x0, y, z1]], dtype=np.float64)

    canvas.fill(_polygon(camera, quad(-400, 400, ez - 400, far)), (90, 120, 110))
    outer = ROAD_HALF_WIDTH + SIDEWALK_WIDTH
    canvas.fill(_polygon(camera, quad(-outer, outer, ez - 200, far)), (170, 175, 175))
    canvas.fill(_polygon(camera, quad(-ROAD_HALF_WIDTH, ROAD_HALF_WIDTH, ez - 200, far)), (80, 80, 80))
    for x in (-ROAD_HALF_WIDTH + 0.15, ROAD_HALF_WIDTH - 0.15):
        canvas.fill(_polygon(camera, quad(x - 0.08, x + 0.08, ez - 200, far, 0.005)), (230, 230, 230))
    start = math.floor((ez - 20.0) / 9.0) * 9.0
    for z in np.arange(start, ez + 150.0, 9.0):
        if scene.crosswalk_z - 1.0 < z + 3.0 and z < scene.crosswalk_z + CROSSWALK_DEPTH + 1.0:
            continue
        canvas.fill(_polygon(camera, quad(-0.08, 0.08, z, z + 3.0, 0.005)), (40, 200, 230))
    zc = scene.crosswalk_z
    canvas.fill(_polygon(camera, quad(0.1, ROAD_HALF_WIDTH, zc - 1.4, zc - 1.0, 0.005)), (235, 235, 235))
    far_line = zc + CROSSWALK_DEPTH + 1.0
    canvas.fill(_polygon(camera, quad(-ROAD_HALF_WIDTH, -0.1, far_line, far_line + 0.4, 0.005)), (235, 235, 235))
    crosswalk_instance = scene.agents[0].agent_id + 1
    for x in np.arange(-ROAD_HALF_WIDTH + 0.3, ROAD_HALF_WIDTH - 0.3, 0.9):
        canvas.fill(_polygon(camera, quad(x, x + 0.5, zc, zc + CROSSWALK_DEPTH, 0.01)), (240, 240, 240),
                    crosswalk_instance)


def _draw_buildings(canvas: _Canvas, scene: Scene) -> None:
    camera = canvas.camera
    b = scene.buildings
    xs, ys, zs = b[:, [0, 1]], np.stack([np.zeros(len(b)), b[:, 4]], axis=1), b[:, [2, 3]]
    corners = np.stack([np.stack([xs[:, i], ys[:, j], zs[:, k]], axis=1)
                        for i in (0, 1) for j in (0, 1) for k in (0, 1)], axis=1)  # (B, 8, 3)
    cam = camera.to_camera(corners)
    depth = cam[:, :, 2].mean(axis=1)
    in_front = (cam[:, :, 2] >= NEAR_PLANE).all(axis=1)
    behind = (cam[:, :, 2] < NEAR_PLANE).all(axis=1)
    safe = np.where(in_front[:, None], cam[:, :, 2], 1.0)
    u = camera.cx + camera.focal * cam[:, :, 0] / safe
    off_screen = in_front & ((u.max(axis=1) < 0) | (u.min(axis=1) > scene.width))
    for index in np.argsort(-depth, kind="stable"):
        if behind[index] or off_screen[index] or depth[index] > 250.0:
            continue
        if in_front[index]:
            outline = camera.project(cam[index])
        else:
            outline = _silhouette(camera, corners[index])
        canvas.fill(outline, tuple(int(c) for c in scene.building_colors[int(b[index, 5])]))


def _pedestrian_parts(x: float, z: float, height: float, gait: float, along_x: bool, walking: bool):
    """Boxes (x0, x1, y0, y1, z0, z1) and colour slots of a pedestrian figure standing at (x, z)."""
    swing = 0.15 * math.sin(gait) if walking else 0.0
    leg_top = 0.47 * height
    parts = []
    for sign in (-1, 1):
        if along_x:
            lx, lz = x + sign * swing, z + sign * 0.1
        else:
            lx, lz = x + sign * 0.1, z + sign * swing
        parts.append(((lx - 0.08, lx + 0.08, 0.0, leg_top, lz - 0.09, lz + 0.09), 1))
    parts.append(((x - 0.22, x + 0.22, leg_top, 0.85 * height, z - 0.15, z + 0.15), 0))
    parts.append(((x - 0.1, x + 0.1, 0.86 * height, height, z - 0.1, z + 0.1), 2))
    return parts


def _amodal_box(camera: _Camera, corners: np.ndarray) -> tuple[float, float, float, float] | None:
    outline = _silhouette(camera, corners)
    if outline is None:
        return None
    x1, y1 = outline.min(axis=0)
    x2, y2 = outline.max(axis=0)
    return float(x1), float(y1), float(x2), float(y2)


def _visible(box: tuple[float, float, float, float] | None, width: int, height: int, minimum: float = 2.0) -> bool:
    if box is None:
        return False
    x1, y1, x2, y2 = box
    return min(x2, width) - max(x1, 0.0) >= minimum and min(y2, height) - max(y1, 0.0) >= minimum


def _draw_agent(canvas: _Canvas, scene: Scene, agent: Agent, t: int, view: View) -> None:
    camera = canvas.camera
    instance = agent.agent_id + 1
    x, y, z = agent.position[t]
    w, h, length = agent.size
    base = 0.0 if agent.kind in ("pedestrian", "group", "vehicle", "transit_station") else y
    extent = _amodal_box(camera, _box_corners(x - w / 2 - 0.3, x + w / 2 + 0.3, base, base + h + 0.3,
                                              z - length / 2 - 0.3, z + length / 2 + 0.3))
    if agent.kind != "traffic_light" and not _visible(extent, scene.width, scene.height, 0.0):
        return
    if agent.kind == "pedestrian":
        for box, slot in _pedestrian_parts(x, z, h, agent.gait[t], bool(agent.heading_x[t]), bool(agent.walking[t])):
            color = SKIN if slot == 2 else agent.colors[slot]
            canvas.fill(_silhouette(camera, _box_corners(*box)), color, instance)
        corners = _box_corners(x - w / 2, x + w / 2, 0.0, h, z - length / 2, z + length / 2)
    elif agent.kind == "group":
        member_boxes = {}
        for member_index, ((dx, dz, mh), color) in enumerate(zip(agent.members, agent.colors)):
            for box, slot in _pedestrian_parts(x + dx, z + dz, mh, 0.0, False, False):
                canvas.fill(_silhouette(camera, _box_corners(*box)), SKIN if slot == 2 else color, instance)
            mx, mz = x + dx, z + dz
            member = _amodal_box(camera, _box_corners(mx - 0.25, mx + 0.25, 0.0, mh, mz - 0.18, mz + 0.18))
            if _visible(member, scene.width, scene.height):
                member_boxes[member_index] = (max(member[0], 0.0), max(member[1], 0.0),
                                              min(member[2], float(scene.width)), min(member[3], float(scene.height)))
        view.member_boxes[agent.agent_id] = member_boxes
        corners = _box_corners(x - w / 2, x + w / 2, 0.0, h, z - length / 2, z + length / 2)
    elif agent.kind == "vehicle":
        body = _box_corners(x - w / 2, x + w / 2, 0.25, 0.6 * h, z - length / 2, z + length / 2)
        cabin = _box_corners(x - 0.45 * w, x + 0.45 * w, 0.6 * h, h, z - 0.3 * length, z + 0.2 * length)
        for wheel_z in (z - 0.32 * length, z + 0.32 * length):
            wheels = _box_corners(x - w / 2, x + w / 2, 0.0, 0.5, wheel_z - 0.35, wheel_z + 0.35)
            canvas.fill(_silhouette(camera, wheels), (25, 25, 25), instance)
        canvas.fill(_silhouette(camera, body), agent.colors[0], instance)
        canvas.fill(_silhouette(camera, cabin), agent.colors[1], instance)
        corners = _box_corners(x - w / 2, x + w / 2, 0.0, h, z - length / 2, z + length / 2)
    elif agent.kind == "traffic_light":
        pole_x = ROAD_HALF_WIDTH + 0.5
        pole = _box_corners(pole_x - 0.08, pole_x + 0.08, 0.0, y + h + 0.3, z - 0.08, z + 0.08)
        canvas.fill(_silhouette(camera, pole), (50, 50, 50))
        canvas.fill(_silhouette(camera, _box_corners(x, pole_x, y + h, y + h + 0.12, z - 0.05, z + 0.05)), (50, 50, 50))
        corners = _box_corners(x - w / 2, x + w / 2, y, y + h, z - length / 2, z + length / 2)
        canvas.fill(_silhouette(camera, corners), (30, 30, 30), instance)
        red = scene.light[t] == "red"
        face = z - length / 2 - 0.01
        for lamp_y, on, color in ((y + 0.75 * h, red, (40, 40, 255)), (y + 0.25 * h, not red, (90, 230, 60))):
            lamp = np.array([[x - 0.11, lamp_y - 0.11, face], [x + 0.11, lamp_y - 0.11, face],
                             [x + 0.11, lamp_y + 0.11, face], [x - 0.11, lamp_y + 0.11, face]])
            canvas.fill(_polygon(camera, lamp), color if on else tuple(c // 4 for c in color), instance)
    elif agent.kind == "sign":
        canvas.fill(_silhouette(camera, _box_corners(x - 0.04, x + 0.04, 0.0, y, z - 0.04, z + 0.04)), (60, 60, 60))
        corners = _box_corners(x - w / 2, x + w / 2, y, y + h, z - length / 2, z + length / 2)
        canvas.fill(_silhouette(camera, corners), (200, 110, 20), instance)
        inner = _box_corners(x - 0.2, x + 0.2, y + 0.1, y + h - 0.1, z - length / 2 - 0.01, z - length / 2)
        canvas.fill(_silhouette(camera, inner), (250, 250, 250), instance)
    elif agent.kind == "transit_station":
        corners = _box_corners(x - w / 2, x + w / 2, 0.0, h, z - length / 2, z + length / 2)
        canvas.fill(_silhouette(camera, corners), agent.colors[0], instance)
        roof = _box_corners(x - w / 2 - 0.1, x + w / 2 + 0.1, h, h + 0.15, z - length / 2 - 0.1, z + length / 2 + 0.1)
        canvas.fill(_silhouette(camera, roof), (70, 70, 90), instance)
    else:
        return
    box = _amodal_box(camera, corners)
    centre_depth = camera.to_camera(agent.position[t] + np.array([0.0, h / 2, 0.0]))[2]
    if centre_depth >= 1.0 and _visible(box, scene.width, scene.height):
        view.boxes[agent.agent_id] = box


def _crosswalk_box(camera: _Camera, scene: Scene) -> tuple[float, float, float, float] | None:
    zc = scene.crosswalk_z
    area = np.array([[-ROAD_HALF_WIDTH, 0.0, zc], [ROAD_HALF_WIDTH, 0.0, zc],
                     [ROAD_HALF_WIDTH, 0.0, zc + CROSSWALK_DEPTH], [-ROAD_HALF_WIDTH, 0.0, zc + CROSSWALK_DEPTH]])
    outline = _polygon(camera, area)
    if outline is None:
        return None
    (x1, y1), (x2, y2) = outline.min(axis=0), outline.max(axis=0)
    return float(x1), float(y1), float(x2), float(y2)


def render_view(scene: Scene, t: int, view: str = "front") -> View:
    """Render frame `t` as seen by camera `view` (front, left or right)."""
    camera = _Camera(scene, t, view)
    canvas = _Canvas(scene, camera)
    result = View(image=canvas.image, instances=canvas.instances, boxes={}, occlusion={}, member_boxes={})
    _ground(canvas, scene, t)
    _draw_buildings(canvas, scene)
    movers = [a for a in scene.agents if a.kind != "crosswalk"]
    centres = np.array([a.position[t] + np.array([0.0, a.size[1] / 2, 0.0]) for a in movers])
    depth = camera.to_camera(centres)[:, 2] if movers else np.zeros(0)
    for index in np.argsort(-depth, kind="stable"):
        _draw_agent(canvas, scene, movers[int(index)], t, result)
    box = _crosswalk_box(camera, scene)
    if _visible(box, scene.width, scene.height):
        result.boxes[scene.agents[0].agent_id] = box
    for agent_id, (x1, y1, x2, y2) in result.boxes.items():
        result.boxes[agent_id] = (max(x1, 0.0), max(y1, 0.0), min(x2, float(scene.width)), min(y2, float(scene.height)))
        fraction = canvas.visible_fraction(agent_id + 1)
        result.occlusion[agent_id] = 0 if fraction >= 0.75 else 1 if fraction >= 0.25 else 2
    return result
