"""Forward kinematics of the AgileX Piper with Pinocchio.

The model is the project's own kinematic-chain URDF (config/piper_description.urdf). Joint angles are
the CAN joint values in radians, in the SDK's sign and zero convention, so recorded follower joints can
be fed in unchanged.
"""

from __future__ import annotations

import importlib.resources
import threading
from pathlib import Path
from typing import Literal

import numpy as np
import pinocchio as pin

# Installed with the product as package data (config/ of the source tree, see pyproject.toml).
DEFAULT_URDF_PATH = Path(str(importlib.resources.files("isr_teleop_config"))) / "piper_description.urdf"

#: Tool-centre point of the official gripper: 145 mm along the flange z axis (the SDK TCP demo).
DEFAULT_TCP_OFFSET_M = 0.145

N_ARM_JOINTS = 6
FLANGE_FRAME = "link6"
ARM_JOINT_NAMES = tuple(f"joint{i}" for i in range(1, N_ARM_JOINTS + 1))

Frame = Literal["tcp", "flange"]


class PiperKinematics:
    """Piper forward kinematics for single poses and whole trajectories.

    `frame="tcp"` (the default everywhere) is the point `tcp_offset_m` along the flange z axis;
    `frame="flange"` is link6, the frame of the arm's own end-pose feedback.
    Array methods accept `(6,)` or `(T, 6)` joint arrays and keep the leading shape:
    `(6,) -> (3,)` / `(4, 4)`, `(T, 6) -> (T, 3)` / `(T, 4, 4)`.
    One instance may be shared between threads: calls are serialized on its Pinocchio data buffer.
    """

    def __init__(
        self,
        tcp_offset_m: float = DEFAULT_TCP_OFFSET_M,
        urdf_path: str | Path | None = None,
    ) -> None:
        if not np.isfinite(tcp_offset_m):
            raise ValueError(f"tcp_offset_m must be finite, got {tcp_offset_m!r}")
        self.urdf_path = Path(urdf_path) if urdf_path is not None else DEFAULT_URDF_PATH
        if not self.urdf_path.is_file():
            raise FileNotFoundError(f"Piper URDF not found: {self.urdf_path}")
        self.tcp_offset_m = float(tcp_offset_m)
        self.model = pin.buildModelFromUrdf(str(self.urdf_path))
        for name in ARM_JOINT_NAMES:
            if not self.model.existJointName(name):
                raise ValueError(f"{self.urdf_path} has no joint named {name!r}")
        # The arm joints must be the first six configuration entries: CAN joints map to q[0:6].
        self._arm_q_index = [self.model.joints[self.model.getJointId(n)].idx_q for n in ARM_JOINT_NAMES]
        if self._arm_q_index != list(range(N_ARM_JOINTS)):
            raise ValueError(f"{self.urdf_path}: arm joints are not q[0:6] (got {self._arm_q_index})")

        self._flange_id = self.model.getFrameId(FLANGE_FRAME)
        flange = self.model.frames[self._flange_id]
        tcp_placement = flange.placement * pin.SE3(np.eye(3), np.array([0.0, 0.0, self.tcp_offset_m]))
        self._tcp_id = self.model.addFrame(
            pin.Frame("tcp", flange.parentJoint, self._flange_id, tcp_placement, pin.FrameType.OP_FRAME)
        )
        self._arm_joint_ids = [self.model.getJointId(n) for n in ARM_JOINT_NAMES]
        self.data = self.model.createData()
        self._lock = threading.Lock()
        # Fingers stay at their neutral (closed) position: they do not move the flange or the TCP.
        self._q = pin.neutral(self.model)
        lower = self.model.lowerPositionLimit[:N_ARM_JOINTS].copy()
        upper = self.model.upperPositionLimit[:N_ARM_JOINTS].copy()
        self.joint_limits_rad = np.stack([lower, upper], axis=1)

    # ------------------------------------------------------------------ helpers
    def _frame_id(self, frame: Frame) -> int:
        if frame == "tcp":
            return self._tcp_id
        if frame == "flange":
            return self._flange_id
        raise ValueError(f"frame must be 'tcp' or 'flange', got {frame!r}")

    @staticmethod
    def _as_joint_matrix(joints_rad) -> tuple[np.ndarray, bool]:
        q = np.asarray(joints_rad, dtype=np.float64)
        single = q.ndim == 1
        if single:
            q = q[None, :]
        if q.ndim != 2 or q.shape[1] != N_ARM_JOINTS:
            raise ValueError(f"joints_rad must have shape (6,) or (T, 6), got {np.shape(joints_rad)}")
        if not np.all(np.isfinite(q)):
            bad = int(np.flatnonzero(~np.all(np.isfinite(q), axis=1))[0])
            raise ValueError(f"joints_rad contains NaN or inf at frame {bad}")
        return q, single

    def _place(self, q6: np.ndarray) -> None:
        self._q[:N_ARM_JOINTS] = q6
        pin.forwardKinematics(self.model, self.data, self._q)

    # ------------------------------------------------------------------ public API
    def ee_positions(self, joints_rad, frame: Frame = "tcp") -> np.ndarray:
        """End-effector positions in metres, base frame: `(T, 6) -> (T, 3)`, `(6,) -> (3,)`."""
        q, single = self._as_joint_matrix(joints_rad)
        frame_id = self._frame_id(frame)
        out = np.empty((q.shape[0], 3))
        # A plain loop over Pinocchio is ~1.5 µs per frame: 10 000 frames take ~15 ms.
        with self._lock:
            for i in range(q.shape[0]):
                self._place(q[i])
                out[i] = pin.updateFramePlacement(self.model, self.data, frame_id).translation
        return out[0] if single else out

    def ee_poses(self, joints_rad, frame: Frame = "tcp") -> np.ndarray:
        """Homogeneous end-effector transforms: `(T, 6) -> (T, 4, 4)`, `(6,) -> (4, 4)`."""
        q, single = self._as_joint_matrix(joints_rad)
        frame_id = self._frame_id(frame)
        out = np.empty((q.shape[0], 4, 4))
        with self._lock:
            for i in range(q.shape[0]):
                self._place(q[i])
                out[i] = pin.updateFramePlacement(self.model, self.data, frame_id).homogeneous
        return out[0] if single else out

    def ee_rotations(self, joints_rad, frame: Frame = "tcp") -> np.ndarray:
        """Rotation matrices of the end-effector frame, `(T, 3, 3)` (input for ISR's orientation term)."""
        return self.ee_poses(joints_rad, frame)[..., :3, :3]

    def link_positions(self, joints_rad) -> np.ndarray:
        """`(9, 3)` points for drawing the arm: base, joint1..joint6 origins, flange, TCP (in order)."""
        q, single = self._as_joint_matrix(joints_rad)
        if not single:
            raise ValueError(f"link_positions takes one pose of shape (6,), got {np.shape(joints_rad)}")
        with self._lock:
            self._place(q[0])
            points = [np.zeros(3)]
            points += [self.data.oMi[j].translation.copy() for j in self._arm_joint_ids]
            points.append(pin.updateFramePlacement(self.model, self.data, self._flange_id).translation.copy())
            points.append(pin.updateFramePlacement(self.model, self.data, self._tcp_id).translation.copy())
        return np.array(points)


def rpy_from_rotation(rotation: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw (rad) with R = Rz(yaw)·Ry(pitch)·Rx(roll), the convention of the Piper end pose."""
    r = np.asarray(rotation, dtype=np.float64)
    pitch = np.arctan2(-r[..., 2, 0], np.hypot(r[..., 0, 0], r[..., 1, 0]))
    yaw = np.arctan2(r[..., 1, 0], r[..., 0, 0])
    roll = np.arctan2(r[..., 2, 1], r[..., 2, 2])
    return np.stack([roll, pitch, yaw], axis=-1)
