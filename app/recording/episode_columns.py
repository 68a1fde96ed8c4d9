"""The numeric columns of the episode being recorded, kept beside lerobot's own episode buffer.

They are handed to the copy worker as the save begins, so it selects the frames to keep while
lerobot is still writing the raw dataset. Each column has the dtype and shape
:func:`app.datasets.reader.read_episode` gives the committed one: rows x the feature's shape, a
shape-(1,) feature one value per row.
"""

from __future__ import annotations

import numpy as np

from app.datasets.features import column_shape

_NOT_NUMERIC = ("video", "image", "string")


class EpisodeColumns:
    """Rows appended frame by frame into arrays that grow by doubling (a few microseconds a frame)."""

    def __init__(self, features: dict, *, initial_rows: int = 4096):
        self._features = {key: ft for key, ft in features.items() if ft["dtype"] not in _NOT_NUMERIC}
        self._initial_rows = max(1, initial_rows)
        self._buffers: dict[str, np.ndarray] = {}
        self._capacity = 0
        self._rows = 0

    def __len__(self) -> int:
        return self._rows

    def clear(self) -> None:
        self._rows = 0  # the buffers are reused by the next episode

    def add(self, frame: dict) -> None:
        """One frame's values (a frame missing a feature is lerobot's error to report, not ours)."""
        if self._rows == self._capacity:
            self._grow()
        row = self._rows
        for key, buffer in self._buffers.items():
            buffer[row] = np.reshape(frame[key], buffer.shape[1:])  # a shape-(1,) value into its one slot
        self._rows += 1

    def columns(self) -> dict[str, np.ndarray]:
        """Copies of the rows so far (the buffers are overwritten by the next episode)."""
        return {key: buffer[:self._rows].copy() for key, buffer in self._buffers.items()}

    def _grow(self) -> None:
        rows = max(self._initial_rows, 2 * self._capacity)
        grown = {}
        for key, feature in self._features.items():
            buffer = np.empty(column_shape(feature, rows), dtype=feature["dtype"])
            old = self._buffers.get(key)
            if old is not None:
                buffer[:self._rows] = old[:self._rows]
            grown[key] = buffer
        self._buffers, self._capacity = grown, rows
