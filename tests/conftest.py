"""Test-suite wide settings: datasets never reach for the Hub, FFmpeg stays quiet."""

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_DISABLE_PROGRESS_BARS", "1")

from app.cli import quiet_ffmpeg  # noqa: E402

quiet_ffmpeg()
