"""Feature schema of the raw and the ISR-standardized LeRobot datasets.

Units are fixed by this schema: joints in radians, gripper opening and end-effector
position in metres, capture times in CLOCK_REALTIME nanoseconds (int64, because
LeRobot returns float features as float32, which cannot hold epoch seconds).
"""

from __future__ import annotations

import copy

ROBOT_TYPE = "piper"

JOINT_NAMES = ("joint_1", "joint_2", "joint_3", "joint_4", "joint_5", "joint_6", "gripper")
EE_POS_NAMES = ("x", "y", "z")

STATE_KEY = "observation.state"
ACTION_KEY = "action"
EE_POS_KEY = "observation.ee_pos"
CAPTURE_TIME_KEY = "capture_time_ns"
SOURCE_FRAME_INDEX_KEY = "source_frame_index"
IMAGE_KEY_PREFIX = "observation.images."

# Column of observation.state holding the gripper opening in metres.
GRIPPER_STATE_COLUMN = JOINT_NAMES.index("gripper")
# Column of capture_time_ns holding the control tick's own time.
TICK_TIME_COLUMN = 0


DEPTH_SUFFIX = "_depth"


def image_key(camera_name: str) -> str:
    return IMAGE_KEY_PREFIX + camera_name


def depth_key(camera_name: str) -> str:
    """The depth stream of a camera (millimetres, aligned to its colour image), LeRobot's naming."""
    return IMAGE_KEY_PREFIX + camera_name + DEPTH_SUFFIX


def depth_keys(features: dict) -> list[str]:
    """Video features that hold depth maps (LeRobot's ``info.is_depth_map``)."""
    return [k for k, ft in features.items() if ft.get("dtype") == "video" and (ft.get("info") or {}).get("is_depth_map")]


def build_features(
    camera_names: tuple[str, ...] | list[str] = ("front", "wrist"),
    height: int = 480,
    width: int = 640,
    *,
    depth_cameras: tuple[str, ...] | list[str] = (),
) -> dict:
    """Features of the raw dataset: one row per control tick."""
    camera_names = tuple(camera_names)
    if len(set(camera_names)) != len(camera_names):
        raise ValueError(f"camera names must be unique, got {camera_names}")
    for name in camera_names:
        if not name or "/" in name or "." in name:
            raise ValueError(f"camera name {name!r} must be non-empty without '/' or '.'")
    if height <= 0 or width <= 0:
        raise ValueError(f"image size must be positive, got {height}x{width}")

    features: dict = {
        STATE_KEY: {"dtype": "float32", "shape": (len(JOINT_NAMES),), "names": list(JOINT_NAMES)},
        ACTION_KEY: {"dtype": "float32", "shape": (len(JOINT_NAMES),), "names": list(JOINT_NAMES)},
    }
    for name in camera_names:
        features[image_key(name)] = {
            "dtype": "video",
            "shape": (height, width, 3),
            "names": ["height", "width", "channels"],
        }
    for name in depth_cameras:
        if name not in camera_names:
            raise ValueError(f"depth camera {name!r} is not one of the cameras {camera_names}")
        features[depth_key(name)] = {
            "dtype": "video",
            "shape": (height, width, 1),
            "names": ["height", "width", "channels"],
            "info": {"is_depth_map": True},
        }
    features[EE_POS_KEY] = {"dtype": "float32", "shape": (len(EE_POS_NAMES),), "names": list(EE_POS_NAMES)}
    features[CAPTURE_TIME_KEY] = {
        "dtype": "int64",
        "shape": (2 + len(camera_names),),
        "names": ["tick", "follower", *camera_names],
    }
    return features


def isr_features(raw_features: dict) -> dict:
    """Features of the standardized dataset: the raw ones plus the source row index."""
    if SOURCE_FRAME_INDEX_KEY in raw_features:
        raise ValueError(f"raw features already contain {SOURCE_FRAME_INDEX_KEY!r}")
    features = copy.deepcopy(raw_features)
    features[SOURCE_FRAME_INDEX_KEY] = {"dtype": "int64", "shape": (1,), "names": None}
    return features


def user_features(features: dict) -> dict:
    """Features as declared by a caller: without LeRobot's automatic columns and video info.

    Used to compare a dataset on disk (whose info.json carries extra keys) with the
    schema a writer is about to use.
    """
    automatic = {"timestamp", "frame_index", "episode_index", "index", "task_index"}
    out = {}
    for key, ft in features.items():
        if key in automatic:
            continue
        names = ft.get("names")
        out[key] = {
            "dtype": ft["dtype"],
            "shape": tuple(ft["shape"]),
            "names": list(names) if isinstance(names, (list, tuple)) else names,
        }
        if (ft.get("info") or {}).get("is_depth_map"):
            out[key]["info"] = {"is_depth_map": True}  # a declaration, not video info: the encoder depends on it
    return out


def column_shape(feature: dict, rows: int) -> tuple[int, ...]:
    """The shape of `rows` rows of a numeric feature as the product holds a column of an episode: rows x
    the feature's shape, and a shape-(1,) feature one value per row (parquet stores it as a scalar)."""
    shape = tuple(feature["shape"])
    return (rows,) if shape == (1,) else (rows, *shape)


def video_keys(features: dict) -> list[str]:
    return [key for key, ft in features.items() if ft["dtype"] == "video"]
