# Two commands do all the set-up on a fresh machine: `make demo` and `make test`.
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

# python3.12 from PATH when it actually runs (a pyenv shim may exist without the version
# being selected), else the pyenv 3.12 interpreter these machines have.
PYTHON312 := $(shell \
	if python3.12 -c 'import sys' >/dev/null 2>&1; then command -v python3.12; \
	else ls -d $${PYENV_ROOT:-$$HOME/.pyenv}/versions/3.12*/bin/python3.12 2>/dev/null | sort -V | tail -n 1; fi)

.PHONY: test demo install system-deps bench clean

# pyrealsense2 (a dev dependency: the RealSense tests run through librealsense) loads the system's
# libusb-1.0 at import. On Debian/Ubuntu, install libusb-1.0-0 when it is missing (sudo only when
# not root); elsewhere, or when that fails, stop and say what to install.
define INSTALL_LIBUSB
if { ldconfig -p 2>/dev/null || /sbin/ldconfig -p 2>/dev/null; } | grep -q 'libusb-1\.0\.so'; then exit 0; fi; \
if dpkg -s libusb-1.0-0 >/dev/null 2>&1; then exit 0; fi; \
if ! command -v apt-get >/dev/null 2>&1; then \
	echo "error: libusb-1.0 is missing (pyrealsense2 needs it); install it with your package manager (Debian/Ubuntu: libusb-1.0-0)" >&2; exit 1; fi; \
if [ "$$(id -u)" = 0 ]; then SUDO=; \
elif command -v sudo >/dev/null 2>&1; then SUDO=sudo; \
else echo "error: libusb-1.0 is missing and installing it needs root: run 'apt-get install -y libusb-1.0-0' as root" >&2; exit 1; fi; \
echo "installing libusb-1.0-0 (needed by pyrealsense2)"; \
$$SUDO apt-get install -y libusb-1.0-0 || { $$SUDO apt-get update && $$SUDO apt-get install -y libusb-1.0-0; } || { \
	echo "error: could not install libusb-1.0-0; run 'sudo apt-get install -y libusb-1.0-0' and try again" >&2; exit 1; }
endef

# torchcodec, the video decoder LeRobotDataset uses by default (and one the tests read the standardized
# copy with), loads the system's FFmpeg shared libraries (FFmpeg 4 to 8: libavdevice.so.58 to .62).
# On Debian/Ubuntu, install the distribution's libavdevice package when none is there: it pulls in
# libavcodec, libavformat, libavfilter, libavutil, libswscale and libswresample.
define INSTALL_FFMPEG_LIBS
if { ldconfig -p 2>/dev/null || /sbin/ldconfig -p 2>/dev/null; } | grep -Eq 'libavdevice\.so\.(58|59|60|61|62) '; then exit 0; fi; \
if ! command -v apt-get >/dev/null 2>&1; then \
	echo "error: FFmpeg's shared libraries are missing (torchcodec needs FFmpeg 4-8); install them with your package manager" >&2; exit 1; fi; \
if [ "$$(id -u)" = 0 ]; then SUDO=; \
elif command -v sudo >/dev/null 2>&1; then SUDO=sudo; \
else echo "error: FFmpeg's shared libraries are missing and installing them needs root: run 'apt-get install -y libavdevice59' (or your release's libavdevice) as root" >&2; exit 1; fi; \
find_pkg() { apt-cache search --names-only '^libavdevice[0-9]+$$' | awk '{print $$1}' | sort -V | tail -n 1; }; \
PKG=$$(find_pkg); if [ -z "$$PKG" ]; then $$SUDO apt-get update && PKG=$$(find_pkg); fi; \
if [ -z "$$PKG" ]; then echo "error: no libavdevice package found; install FFmpeg's shared libraries (4-8)" >&2; exit 1; fi; \
echo "installing $$PKG and the FFmpeg libraries it needs (torchcodec loads them)"; \
$$SUDO apt-get install -y --no-install-recommends $$PKG || { $$SUDO apt-get update && $$SUDO apt-get install -y --no-install-recommends $$PKG; } || { \
	echo "error: could not install $$PKG; run 'sudo apt-get install -y $$PKG' and try again" >&2; exit 1; }
endef

$(PY):
	@if [ -z "$(PYTHON312)" ]; then \
		echo "error: Python 3.12 not found (need python3.12 on PATH or a pyenv 3.12 install)" >&2; exit 1; fi
	$(PYTHON312) -m venv $(VENV)

$(STAMP): $(PY) pyproject.toml
	@$(INSTALL_LIBUSB)
	@$(INSTALL_FFMPEG_LIBS)
	$(PY) -m pip install --upgrade pip
	$(PY) -m pip install -e '.[dev]'
	@$(PY) -c 'import pyrealsense2' || { \
		echo "error: pyrealsense2 is installed but does not import (is libusb-1.0 installed?)" >&2; exit 1; }
	@$(PY) -c 'from torchcodec.decoders import VideoDecoder' 2>/dev/null || { \
		echo "error: torchcodec is installed but does not load (are FFmpeg's shared libraries 4-8 installed?)" >&2; exit 1; }
	touch $(STAMP)

install: $(STAMP)

system-deps:
	@$(INSTALL_LIBUSB)
	@$(INSTALL_FFMPEG_LIBS)

# The FFmpeg libraries are checked on every run too: a venv installed before they were needed has its stamp.
# One pytest worker per core: the real-time tests in series on one, the batch modules beside them
# (tests/conftest.py); the groups in the order conftest gives them.
test: $(STAMP)
	@$(INSTALL_FFMPEG_LIBS)
	$(PY) -m pytest -q -n auto --dist loadgroup --no-loadscope-reorder

demo: $(STAMP)
	$(VENV)/bin/isr-teleop demo

# The quick benchmarks; bench_record.py (about 20 min) and bench_offline.py are run by hand.
bench: $(STAMP)
	$(PY) benchmarks/bench_isr.py
	$(PY) benchmarks/bench_drivers.py

clean:
	rm -rf $(VENV) build *.egg-info
