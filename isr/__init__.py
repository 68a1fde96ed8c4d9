"""ISR: Information-Standardized trajectory Resampling, plus Piper kinematics, baselines and metrics.

Pure computation (numpy, numba, pinocchio). `isr.kinematics` is imported on first use so that code
which only resamples does not load Pinocchio.
"""

from isr.baselines import douglas_peucker, equal_chord, uniform
from isr.calibrate import CalibrationResult, calibrate
from isr.metrics import ResampleSummary, summarize
from isr.params import ISRParams, ISRResult
from isr.resample import resample

__all__ = [
    "ISRParams",
    "ISRResult",
    "resample",
    "calibrate",
    "CalibrationResult",
    "summarize",
    "ResampleSummary",
    "uniform",
    "equal_chord",
    "douglas_peucker",
    "kinematics",
]


def __getattr__(name: str):
    if name == "kinematics":
        import importlib

        return importlib.import_module("isr.kinematics")
    raise AttributeError(f"module 'isr' has no attribute {name!r}")
