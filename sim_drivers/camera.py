"""Simulated RealSense: renders the simulated Piper, its gripper and a box on a table.

Two views: "front" (a fixed third-person camera) and "wrist" (a camera on the gripper, following
the flange through `PiperKinematics.ee_poses`). Each frame carries its frame number as a strip of
large black/white blocks across the top rows, which survives lossy video compression, so a recorded
dataset can be checked frame by frame against what the camera produced (`decode_frame_index`).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np

from drivers.cameras.base import SourceFrame
from isr.kinematics import PiperKinematics

VIEWS = ("front", "wrist")

# ---------------------------------------------------------------------------------- frame stamp
# Layout: 32 blocks across the top band, each (width // 32) px square: a white and a black reference
# block (the threshold adapts to whatever the codec did to the levels), 24 data bits (Gray code of
# the index, MSB first: consecutive frames differ in one block, so inter-frame prediction has almost
# nothing to carry over wrongly), then a 6-bit CRC over the 24 bits.
STAMP_BLOCKS = 32
STAMP_DATA_BITS = 24
STAMP_CHECK_BITS = 6
STAMP_MODULUS = 1 << STAMP_DATA_BITS  # indices wrap after 16.7 M frames (6.4 days at 30 fps)
_CRC6_POLY = 0b1000011  # x^6 + x + 1
_MIN_CONTRAST = 80.0  # white minus black reference, in 0..255 levels
_MIN_MARGIN = 0.2  # each block must sit at least this fraction of the contrast away from the threshold


def stamp_block_px(width: int) -> int:
    return width // STAMP_BLOCKS


def stamp_band_px(width: int) -> int:
    """Height of the top band reserved for the stamp; the scene is never visible there."""
    return stamp_block_px(width)


def _crc6(value: int) -> int:
    register = value << STAMP_CHECK_BITS
    for bit in range(STAMP_DATA_BITS + STAMP_CHECK_BITS - 1, STAMP_CHECK_BITS - 1, -1):
        if register & (1 << bit):
            register ^= _CRC6_POLY << (bit - STAMP_CHECK_BITS)
    return register & ((1 << STAMP_CHECK_BITS) - 1)


def _stamp_bits(index: int) -> list[int]:
    value = index % STAMP_MODULUS
    gray = value ^ (value >> 1)
    data = [(gray >> (STAMP_DATA_BITS - 1 - i)) & 1 for i in range(STAMP_DATA_BITS)]
    crc = _crc6(gray)
    check = [(crc >> (STAMP_CHECK_BITS - 1 - i)) & 1 for i in range(STAMP_CHECK_BITS)]
    return [1, 0] + data + check


def stamp_frame_index(image: np.ndarray, index: int) -> None:
    """Paint `index` into the top band of `image` (HxWx3 uint8, in place)."""
    height, width = image.shape[:2]
    block = stamp_block_px(width)
    if block < 8 or height < 4 * block:
        raise ValueError(f"image {width}x{height} is too small for a frame stamp")
    image[: stamp_band_px(width)] = 0
    for position, bit in enumerate(_stamp_bits(index)):
        if bit:
            image[:block, position * block : (position + 1) * block] = 255


def decode_frame_index(image: np.ndarray) -> int:
    """Read the frame index stamped by `SimCameraSource` (modulo 2**24). Raises ValueError when the
    image carries no readable stamp (no reference contrast, an ambiguous block, or a failed check)."""
    image = np.asarray(image)
    if image.ndim not in (2, 3) or image.shape[1] < STAMP_BLOCKS * 8:
        raise ValueError(f"image of shape {image.shape} cannot carry a frame stamp")
    width = image.shape[1]
    block = stamp_block_px(width)
    inset = block // 4  # block edges ring after compression; judge the centre only
    band = image[inset : block - inset, : STAMP_BLOCKS * block].astype(np.float32)
    if band.ndim == 3:
        band = band.mean(axis=2)
    columns = band.mean(axis=0).reshape(STAMP_BLOCKS, block)[:, inset : block - inset]
    means = columns.mean(axis=1)
    white, black = float(means[0]), float(means[1])
    contrast = white - black
    if contrast < _MIN_CONTRAST:
        raise ValueError(f"no frame stamp: reference blocks differ by {contrast:.0f} levels")
    threshold = (white + black) / 2
    payload = means[2:]
    if np.any(np.abs(payload - threshold) < _MIN_MARGIN * contrast):
        raise ValueError("no frame stamp: a block is neither black nor white")
    bits = (payload > threshold).astype(int)
    gray = int("".join(map(str, bits[:STAMP_DATA_BITS])), 2)
    check = int("".join(map(str, bits[STAMP_DATA_BITS:])), 2)
    if _crc6(gray) != check:
        raise ValueError("no frame stamp: check bits do not match")
    value = 0
    while gray:  # Gray → binary
        value ^= gray
        gray >>= 1
    return value


# ---------------------------------------------------------------------------------- the scene
#: Two places on the table the synthetic operator moves the box between (x, y in the base frame, m).
DEFAULT_ZONES_XY = ((0.30, -0.10), (0.30, 0.10))
DEFAULT_BOX_SIZE_M = 0.045
TABLE_Z_M = 0.0  # the arm's base stands on the table


@dataclass
class SimBox:
    name: str
    size_m: float
    color_rgb: tuple[int, int, int]
    position_m: np.ndarray  # centre, base frame

    def __post_init__(self) -> None:
        self.position_m = np.asarray(self.position_m, dtype=np.float64).copy()


@dataclass
class SimScene:
    """The table, its markers and boxes. `update()` with the gripper pose attaches a box to a
    closed gripper near it and puts it down on the table when the gripper opens again.
    Shared by both camera sources (their threads), hence the lock."""

    boxes: list[SimBox] = field(default_factory=lambda: [
        SimBox("red_box", DEFAULT_BOX_SIZE_M, (200, 40, 40),
               np.array([*DEFAULT_ZONES_XY[0], TABLE_Z_M + DEFAULT_BOX_SIZE_M / 2]))
    ])
    #: Flat coloured squares on the table: (x, y, edge_m, rgb).
    markers: list[tuple[float, float, float, tuple[int, int, int]]] = field(default_factory=lambda: [
        (*DEFAULT_ZONES_XY[0], 0.08, (120, 150, 200)),
        (*DEFAULT_ZONES_XY[1], 0.08, (120, 190, 130)),
    ])
    table_z_m: float = TABLE_Z_M
    table_x_m: tuple[float, float] = (-0.20, 0.65)
    table_y_m: tuple[float, float] = (-0.45, 0.45)
    grasp_radius_m: float = 0.05  # TCP within this of a box centre counts as "in the gripper"
    attach_below_m: float = 0.045  # gripper opening that grips the box
    release_above_m: float = 0.055  # opening that lets go (hysteresis against flicker)
    held: str | None = None

    def __post_init__(self) -> None:
        self._lock = threading.Lock()

    def update(self, tcp_position_m: np.ndarray, gripper_m: float) -> None:
        tcp = np.asarray(tcp_position_m, dtype=np.float64)
        with self._lock:
            if self.held is None:
                if gripper_m < self.attach_below_m:
                    for box in self.boxes:
                        if np.linalg.norm(box.position_m - tcp) < self.grasp_radius_m:
                            self.held = box.name
                            break
                return
            box = next(b for b in self.boxes if b.name == self.held)
            if gripper_m > self.release_above_m:
                self.held = None
                box.position_m = np.array([tcp[0], tcp[1], self.table_z_m + box.size_m / 2])
            else:
                # Hangs between the fingertips, never through the table.
                box.position_m = np.array([tcp[0], tcp[1], max(tcp[2], self.table_z_m + box.size_m / 2)])

    def snapshot(self) -> list[SimBox]:
        with self._lock:
            return [SimBox(b.name, b.size_m, b.color_rgb, b.position_m) for b in self.boxes]


# ---------------------------------------------------------------------------------- camera geometry
def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Rotation whose columns are the camera axes (x right, y down, z forward) in the world."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    forward = target - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    return np.stack([right, down, forward], axis=1)


FRONT_EYE_M = np.array([0.86, -0.46, 0.50])
FRONT_TARGET_M = np.array([0.15, 0.0, 0.19])
# The wrist camera sits 80 mm off the tool axis at flange level (flange -x, away from the fingers'
# slide axis), pitched 20° towards the tool axis so the finger tips show in the lower half of the
# image, as a D435 on a Piper gripper mount sees them.
WRIST_OFFSET_IN_FLANGE_M = np.array([-0.08, 0.0, 0.0])
WRIST_PITCH_RAD = np.deg2rad(20.0)
NEAR_M = 0.02

# Drawing sizes (metres) and colours (RGB).
LINK_RADIUS_M = 0.024
JOINT_RADIUS_M = 0.032
FINGER_RADIUS_M = 0.008
PALM_Z_IN_FLANGE_M = 0.095
FINGER_TIP_Z_IN_FLANGE_M = 0.150
LINK_COLOR = (205, 208, 214)
LINK_EDGE = (70, 72, 80)
JOINT_COLOR = (40, 44, 52)
FINGER_COLOR = (60, 62, 70)
TABLE_COLOR = (176, 150, 118)
GRID_COLOR = (150, 126, 98)
SHADOW_COLOR = (132, 112, 88)
WALL_TOP = (214, 222, 232)
WALL_BOTTOM = (168, 178, 192)


def _wrist_camera_in_flange() -> tuple[np.ndarray, np.ndarray]:
    c, s = np.cos(WRIST_PITCH_RAD), np.sin(WRIST_PITCH_RAD)
    forward = np.array([s, 0.0, c])  # tilted from flange +z towards +x (the fingers' side)
    down = np.array([c, 0.0, -s])
    right = np.cross(down, forward)
    return np.stack([right, down, forward], axis=1), WRIST_OFFSET_IN_FLANGE_M


def _clip_polygon_near(points_cam: np.ndarray) -> np.ndarray:
    """Sutherland–Hodgman against the plane z = NEAR_M (camera coordinates)."""
    out = []
    count = len(points_cam)
    for i in range(count):
        a, b = points_cam[i], points_cam[(i + 1) % count]
        a_in, b_in = a[2] >= NEAR_M, b[2] >= NEAR_M
        if a_in:
            out.append(a)
        if a_in != b_in:
            t = (NEAR_M - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out) if out else np.empty((0, 3))


def _box_corners(center: np.ndarray, size: float) -> np.ndarray:
    h = size / 2
    offsets = np.array([[sx, sy, sz] for sx in (-h, h) for sy in (-h, h) for sz in (-h, h)])
    return center + offsets


# Corner indices of each box face (corners numbered by the sign bits x, y, z) and its outward normal.
_BOX_FACES = (
    ((0, 1, 3, 2), (-1, 0, 0)), ((4, 6, 7, 5), (1, 0, 0)),
    ((0, 4, 5, 1), (0, -1, 0)), ((2, 3, 7, 6), (0, 1, 0)),
    ((0, 2, 6, 4), (0, 0, -1)), ((1, 5, 7, 3), (0, 0, 1)),
)
_LIGHT_DIR = np.array([0.3, -0.4, 0.87]) / np.linalg.norm([0.3, -0.4, 0.87])


def _face_drawing(face, normal) -> tuple[tuple[int, ...], int, float, float]:
    """(corners, the normal's axis, its sign, the face's shade under _LIGHT_DIR)."""
    axis = next(i for i, n in enumerate(normal) if n)
    shade = 0.55 + 0.45 * max(0.0, float(np.dot(np.asarray(normal, dtype=np.float64), _LIGHT_DIR)))
    return face, axis, float(normal[axis]), shade


_BOX_FACE_DRAWING = tuple(_face_drawing(face, normal) for face, normal in _BOX_FACES)


class _Painter:
    """Projects world geometry through one camera pose and draws it with OpenCV (RGB order).

    A frame draws a few dozen small primitives, so the per-primitive projection works on Python
    floats: numpy's per-call overhead on 3-vectors cost more than the drawing itself. The float
    arithmetic is the same as numpy's, operation for operation, so the pixels are too."""

    def __init__(self, width: int, height: int) -> None:
        self.width, self.height = width, height
        # D435 colour intrinsics at 640x480 are ~615 px focal length, scaled for other widths.
        self.focal = 615.0 * width / 640.0
        self.cx, self.cy = width / 2.0, height / 2.0
        self.rotation = np.eye(3)
        self.eye = np.zeros(3)

    def set_pose(self, rotation: np.ndarray, eye: np.ndarray) -> None:
        self.rotation, self.eye = rotation, eye

    def to_camera(self, points_world: np.ndarray) -> np.ndarray:
        return (np.asarray(points_world) - self.eye) @ self.rotation

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        z = points_cam[..., 2:3]
        uv = points_cam[..., :2] * (self.focal / z) + (self.cx, self.cy)
        return np.clip(uv, -1e5, 1e5)

    def _pixels(self, points_cam: np.ndarray) -> np.ndarray:
        return np.round(self.project(points_cam) * 16).astype(np.int32)  # 4 fractional bits

    def _pixel(self, x: float, y: float, z: float) -> tuple[int, int]:
        """`_pixels` of one point, in floats."""
        scale = self.focal / z
        u = min(max(x * scale + self.cx, -1e5), 1e5)
        v = min(max(y * scale + self.cy, -1e5), 1e5)
        return round(u * 16), round(v * 16)  # both round half to even, as np.round

    def polygon(self, image, points_world, color) -> None:
        clipped = _clip_polygon_near(self.to_camera(points_world))
        if len(clipped) >= 3:
            cv2.fillPoly(image, [self._pixels(clipped)], color, cv2.LINE_AA, 4)

    def segment(self, image, a_cam, b_cam, radius_m, color, thickness_px: int | None = None) -> None:
        ax, ay, az = a_cam.tolist()
        bx, by, bz = b_cam.tolist()
        if az < NEAR_M and bz < NEAR_M:
            return
        if az < NEAR_M or bz < NEAR_M:
            if az < NEAR_M:  # a is the one outside
                ax, ay, az, bx, by, bz = bx, by, bz, ax, ay, az
            t = (NEAR_M - az) / (bz - az)
            bx, by, bz = ax + t * (bx - ax), ay + t * (by - ay), az + t * (bz - az)
        if thickness_px is None:
            depth = max((az + bz) / 2, NEAR_M)
            thickness_px = int(min(max(2 * radius_m * self.focal / depth, 1), 120))
        cv2.line(image, self._pixel(ax, ay, az), self._pixel(bx, by, bz), color, thickness_px, cv2.LINE_AA, 4)

    def disc(self, image, center_cam, radius_m, color) -> None:
        x, y, z = center_cam.tolist()
        if z < NEAR_M:
            return
        radius_px = int(min(max(radius_m * self.focal / z, 1), 200) * 16)
        cv2.circle(image, self._pixel(x, y, z), radius_px, color, -1, cv2.LINE_AA, 4)

    def box(self, image, box: SimBox) -> None:
        corners = _box_corners(box.position_m, box.size_m)
        eye = self.eye.tolist()
        for face, axis, sign, shade in _BOX_FACE_DRAWING:
            # The face centre along its normal's axis is the corners' shared coordinate.
            if sign * (eye[axis] - float(corners[face[0], axis])) <= 0:
                continue  # faces away from the camera
            color = tuple(int(c * shade) for c in box.color_rgb)
            self.polygon(image, corners[list(face)], color)

    def table(self, image, scene: SimScene) -> None:
        (x0, x1), (y0, y1), z = scene.table_x_m, scene.table_y_m, scene.table_z_m
        self.polygon(image, np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]]), TABLE_COLOR)
        for x in np.arange(np.ceil(x0 * 10) / 10, x1 + 1e-9, 0.1):
            self.segment(image, *self.to_camera(np.array([[x, y0, z], [x, y1, z]])), 0.0, GRID_COLOR, 1)
        for y in np.arange(np.ceil(y0 * 10) / 10, y1 + 1e-9, 0.1):
            self.segment(image, *self.to_camera(np.array([[x0, y, z], [x1, y, z]])), 0.0, GRID_COLOR, 1)
        for mx, my, edge, color in scene.markers:
            h = edge / 2
            self.polygon(image, np.array([[mx - h, my - h, z], [mx + h, my - h, z],
                                          [mx + h, my + h, z], [mx - h, my + h, z]]) + (0, 0, 0.0005), color)


def _wall(width: int, height: int) -> np.ndarray:
    ramp = np.linspace(0.0, 1.0, height, dtype=np.float32)[:, None, None]
    top, bottom = np.array(WALL_TOP, np.float32), np.array(WALL_BOTTOM, np.float32)
    column = (top * (1 - ramp) + bottom * ramp).astype(np.uint8)
    return np.ascontiguousarray(np.broadcast_to(column, (height, width, 3)))


class SimCameraSource:
    """A `FrameSource` rendering the simulated arm at `fps`, paced on absolute deadlines.

    `pose_source()` returns the follower's `(joints_rad (6,), gripper_m)` at the moment of capture.
    `frames_skipped` counts deadlines that passed while the reader was busy; those frame numbers are
    never produced, so the stamped index shows the gap just as a real camera's frame counter does.
    """

    def __init__(
        self,
        view: str,
        pose_source: Callable[[], tuple[np.ndarray, float]],
        scene: SimScene | None = None,
        width: int = 640,
        height: int = 480,
        fps: float = 30.0,
        *,
        kinematics: PiperKinematics | None = None,
    ) -> None:
        if view not in VIEWS:
            raise ValueError(f"view must be one of {VIEWS}, got {view!r}")
        if width < STAMP_BLOCKS * 8 or height < 4 * stamp_band_px(width):
            raise ValueError(f"{width}x{height} is too small: the frame stamp needs width >= {STAMP_BLOCKS * 8}")
        if not fps > 0:
            raise ValueError(f"fps must be > 0, got {fps!r}")
        self.view = view
        self.pose_source = pose_source
        self.scene = scene if scene is not None else SimScene()
        self.width, self.height, self.fps = int(width), int(height), float(fps)
        self.kinematics = kinematics if kinematics is not None else PiperKinematics()
        self.frames_skipped = 0
        self._painter = _Painter(self.width, self.height)
        self._wall = _wall(self.width, self.height)
        self._front_background: np.ndarray | None = None
        self._wrist_rotation, self._wrist_offset = _wrist_camera_in_flange()
        self._open = False
        self._next_frame_number = 0
        self._next_deadline = 0.0
        self._opened_at = 0.0

    # ------------------------------------------------------------------ FrameSource
    def open(self) -> float:
        self._open = True
        self._next_frame_number = 0
        self._opened_at = time.monotonic()
        self._next_deadline = self._opened_at
        return self.fps

    def align_to(self, epoch: float) -> None:
        """Capture deadlines at ``epoch + k / fps`` (time.monotonic): cameras aligned to one epoch
        expose together, as hardware-synchronised ones do."""
        period = 1.0 / self.fps
        now = time.monotonic()
        self._next_deadline = epoch + max(0, math.ceil((now - epoch) / period)) * period

    def read(self) -> np.ndarray | None:
        frame = self.read_frame()
        return None if frame is None else frame.image

    def read_frame(self) -> SourceFrame | None:
        """The next frame with its number and capture deadline (CLOCK_MONOTONIC, ms)."""
        if not self._open:
            return None
        period = 1.0 / self.fps
        delay = self._next_deadline - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        elif -delay >= period:
            # Missed whole periods: a real sensor would have exposed (and lost) those frames.
            missed = int(-delay // period)
            self.frames_skipped += missed
            self._next_frame_number += missed
            self._next_deadline += missed * period
        if not self._open:
            return None
        joints, gripper_m = self.pose_source()
        number, deadline = self._next_frame_number, self._next_deadline
        image = self.render(joints, gripper_m, frame_index=number, update_scene=True)
        self._next_frame_number += 1
        self._next_deadline += period
        return SourceFrame(image=image, frame_number=number, device_timestamp_ms=deadline * 1e3,
                           timestamp_domain="system_monotonic")

    def close(self) -> None:
        self._open = False

    # ------------------------------------------------------------------ rendering
    def render(
        self, joints_rad, gripper_m: float, frame_index: int | None = 0, *, update_scene: bool = False
    ) -> np.ndarray:
        """One RGB frame of the scene with the arm at `joints_rad` and the gripper `gripper_m` open."""
        joints = np.asarray(joints_rad, dtype=np.float64)
        links = self.kinematics.link_positions(joints)
        flange = self.kinematics.ee_poses(joints, frame="flange")
        if update_scene:
            self.scene.update(links[-1], float(gripper_m))
        painter = self._painter
        if self.view == "front":
            painter.set_pose(look_at(FRONT_EYE_M, FRONT_TARGET_M), FRONT_EYE_M)
            image = self._front_static().copy()
        else:
            rotation = flange[:3, :3] @ self._wrist_rotation
            eye = flange[:3, :3] @ self._wrist_offset + flange[:3, 3]
            painter.set_pose(rotation, eye)
            image = self._wall.copy()
            painter.table(image, self.scene)
        self._draw_dynamic(image, links, flange, float(gripper_m))
        if frame_index is not None:
            stamp_frame_index(image, frame_index)
        return image

    def _front_static(self) -> np.ndarray:
        if self._front_background is None:  # the fixed camera sees the same table every frame
            background = self._wall.copy()
            self._painter.table(background, self.scene)
            self._front_background = background
        return self._front_background

    def _draw_dynamic(self, image, links: np.ndarray, flange: np.ndarray, gripper_m: float) -> None:
        painter = self._painter
        table_z = self.scene.table_z_m
        # Soft shadow: the arm's links flattened onto the table give the eye a depth cue.
        shadow = links.copy()
        shadow[:, 2] = table_z + 0.0008
        shadow_cam = painter.to_camera(shadow)
        for a, b in zip(shadow_cam[:-1], shadow_cam[1:]):
            painter.segment(image, a, b, LINK_RADIUS_M * 0.8, SHADOW_COLOR)

        # Painter's algorithm: everything is queued with its depth, far things drawn first.
        queue: list[tuple[float, Callable[[], None]]] = []
        for box in self.scene.snapshot():
            depth = float(painter.to_camera(box.position_m)[2])
            queue.append((depth, lambda box=box: painter.box(image, box)))

        def add_segment(a, b, radius_m, color, edge_color=None):
            def draw():
                if edge_color is not None:  # a darker rim makes overlapping links readable
                    painter.segment(image, a, b, radius_m + 0.004, edge_color)
                painter.segment(image, a, b, radius_m, color)

            queue.append((float(a[2] + b[2]) / 2, draw))

        links_cam = painter.to_camera(links)
        for a, b in zip(links_cam[:-2], links_cam[1:-1]):  # base → flange; the tool is the gripper
            if np.linalg.norm(a - b) > 1e-6:
                add_segment(a, b, LINK_RADIUS_M, LINK_COLOR, LINK_EDGE)
        for point in links_cam[1:7]:
            queue.append((float(point[2]) - 0.01,
                          lambda p=point: painter.disc(image, p, JOINT_RADIUS_M * 0.55, JOINT_COLOR)))

        rotation, origin = flange[:3, :3], flange[:3, 3]

        def in_flange(x, y, z):
            return painter.to_camera(rotation @ np.array([x, y, z]) + origin)

        add_segment(in_flange(0, 0, 0.0), in_flange(0, 0, PALM_Z_IN_FLANGE_M), 0.026, FINGER_COLOR)
        add_segment(in_flange(0, -0.045, PALM_Z_IN_FLANGE_M), in_flange(0, 0.045, PALM_Z_IN_FLANGE_M),
                    0.012, FINGER_COLOR)
        half = min(max(gripper_m, 0.0), 0.08) / 2 + FINGER_RADIUS_M  # fingers slide along flange y
        for side in (-1.0, 1.0):
            add_segment(in_flange(0, side * half, PALM_Z_IN_FLANGE_M),
                        in_flange(0, side * half, FINGER_TIP_Z_IN_FLANGE_M), FINGER_RADIUS_M, FINGER_COLOR)

        for _, draw in sorted(queue, key=lambda item: -item[0]):
            draw()
