"""Reading one episode of a LeRobot v3.0 dataset from disk: its columns as arrays, its frames on demand.

Reading streams the episode (non-video columns as arrays, video frames decoded one at a time), so
memory stays flat in episode length; any LeRobot v3.0 dataset reads the same way.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from app.datasets.errors import DatasetIntegrityError
from app.datasets.features import column_shape
from app.datasets.layout import (
    committed_episodes,
    data_file_path,
    iter_video_frames,
    read_info,
    video_file_path,
    video_window,
)


@dataclass
class EpisodeData:
    """One episode of a LeRobot dataset on disk.

    `columns` holds every non-video column of the episode's data rows (user features in
    their declared shape, plus timestamp/frame_index/index/... ), each with one row per frame;
    shape-(1,) features (and those automatic columns) are 1-D arrays of length `length`.
    Video frames are not loaded: :meth:`frames` decodes them on demand.
    """

    root: Path
    episode_index: int
    length: int
    fps: int
    tasks: list[str]
    features: dict
    robot_type: str | None
    columns: dict[str, np.ndarray]
    video_files: dict[str, tuple[Path, float, float]] = field(repr=False)

    @property
    def task(self) -> str:
        return self.tasks[0]

    @property
    def video_keys(self) -> list[str]:
        return list(self.video_files)

    def frames(self, key: str) -> Iterator[np.ndarray]:
        """This episode's frames of camera `key`, RGB uint8 HxWx3, in order, decoded lazily.

        Raises DatasetIntegrityError if the video holds fewer frames than the episode has rows.
        """
        path, from_s, to_s = self.video_files[key]
        count = 0
        for image in iter_video_frames(path, from_s, to_s, self.fps):
            if count >= self.length:
                return
            count += 1
            yield image
        if count != self.length:
            raise DatasetIntegrityError(
                f"{key} of episode {self.episode_index} in {self.root}: video has {count} frames, "
                f"data has {self.length} rows"
            )


def _column_to_numpy(column, feature: dict | None) -> np.ndarray:
    column = column.combine_chunks()
    if pa.types.is_fixed_size_list(column.type) or pa.types.is_list(column.type):
        array = column.flatten().to_numpy(zero_copy_only=False).reshape(len(column), -1)
    else:
        array = column.to_numpy(zero_copy_only=False)
    if feature is not None and feature["dtype"] not in ("video", "image", "string"):
        array = array.astype(feature["dtype"], copy=False).reshape(column_shape(feature, len(column)))
    return array


def read_episode(raw_dir: str | Path, episode_index: int) -> EpisodeData:
    """Read episode `episode_index` of the LeRobot dataset at `raw_dir` (a finished episode)."""
    root = Path(raw_dir)
    info = read_info(root)
    rows = committed_episodes(root)
    if not 0 <= episode_index < len(rows):
        raise IndexError(f"{root} has {len(rows)} finished episode(s); there is no episode {episode_index}")
    row = rows[episode_index]
    features = info["features"]
    table = pq.read_table(
        data_file_path(root, info, row), filters=[("episode_index", "==", episode_index)]
    )
    order = np.argsort(table.column("frame_index").to_numpy(), kind="stable")
    if table.num_rows != row["length"]:
        raise DatasetIntegrityError(
            f"episode {episode_index} of {root}: data file has {table.num_rows} rows, metadata says {row['length']}"
        )
    columns = {
        name: _column_to_numpy(table.column(name), features.get(name))[order] for name in table.column_names
    }
    video_files = {}
    for key, ft in features.items():
        if ft["dtype"] == "video":
            from_s, to_s = video_window(row, key)
            video_files[key] = (video_file_path(root, info, row, key), from_s, to_s)
    return EpisodeData(
        root=root,
        episode_index=episode_index,
        length=int(row["length"]),
        fps=int(info["fps"]),
        tasks=list(row["tasks"]),
        features=features,
        robot_type=info.get("robot_type"),
        columns=columns,
        video_files=video_files,
    )


