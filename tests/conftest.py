"""Test-suite wide settings: the product's process start-up (datasets never reach for the Hub,
FFmpeg and torchcodec stay quiet); pytest keeps its own logging."""

from app.startup import configure_process

configure_process(log_level=None)
