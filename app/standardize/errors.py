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
