"""What can go wrong with a dataset on disk, as exceptions the application reports in one line."""

from __future__ import annotations

import errno


class DatasetError(Exception):
    """Base class of the dataset layer's errors."""


class DatasetMismatchError(DatasetError):
    """An existing dataset was recorded with a different fps, feature set or robot type."""


class DatasetIntegrityError(DatasetError):
    """What was written does not match what was recorded (e.g. a video shorter than its rows)."""


class DiskFullError(DatasetError):
    """The disk filled up while writing; the partial episode has been rolled back."""


class DatasetRepairError(DatasetError):
    """A dataset is damaged in a way repair cannot undo without losing finished episodes."""


def is_disk_full(exc: BaseException) -> bool:
    """True if `exc` (or anything in its cause chain) reports ENOSPC.

    lerobot's encoder threads turn the OSError into a RuntimeError carrying only the
    message, so the message is checked as well as errno.
    """
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, OSError) and exc.errno == errno.ENOSPC:
            return True
        if "No space left on device" in str(exc):
            return True
        exc = exc.__cause__ or exc.__context__
    return False


