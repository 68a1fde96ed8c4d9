"""Test-suite wide settings: the product's process start-up (datasets never reach for the Hub,
FFmpeg and torchcodec stay quiet); pytest keeps its own logging."""

from app.startup import configure_process

configure_process(log_level=None)

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def synthetic_recording(tmp_path_factory):
    """Three episodes (steady, hesitant, hurried) shaped like the simulated rig's, with the recorder's
    standardized copy: ``{dir}/raw`` and ``{dir}/isr``. Built once per test session."""
    from synthetic_datasets import build_synthetic_recording

    return build_synthetic_recording(tmp_path_factory.mktemp("synthetic") / "sim")
