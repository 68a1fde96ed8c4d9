"""What can go wrong standardizing a dataset, as errors the command line reports in one line."""

from __future__ import annotations

from app.datasets.errors import DatasetError


class StandardizeOrderError(DatasetError):
    """Episodes must be copied in order: the copy's next episode index is not the one asked for."""


class SourceDatasetError(DatasetError):
    """The source is not a LeRobot v3.0 dataset this tool can standardize."""


class UnsupportedDatasetVersionError(SourceDatasetError):
    """The source is a LeRobot dataset of another format version than v3.0."""


class MissingFeatureError(SourceDatasetError):
    """A feature the selection needs is not in the source dataset."""


class DestinationError(DatasetError):
    """The destination holds something else than a standardized copy of this source."""


class StagingNotSharedError(DatasetError):
    """A worker does not see the source or the staging directory: the storage is not shared."""


class EpisodeFailedError(DatasetError):
    """One episode's standardized copy failed for good (after its retries); the run stopped there."""

    def __init__(self, message: str, *, episode_index: int, attempts: int) -> None:
        super().__init__(message)
        self.episode_index = episode_index
        self.attempts = attempts


class ExecutorUnavailableError(Exception):
    """The chosen executor cannot run: Ray is not installed, or its cluster cannot be reached."""
