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

$(PY):
	@if [ -z "$(PYTHON312)" ]; then \
		echo "error: Python 3.12 not found (need python3.12 on PATH or a pyenv 3.12 install)" >&2; exit 1; fi
	$(PYTHON312) -m venv $(VENV)

$(STAMP): $(PY) pyproject.toml
	@$(INSTALL_LIBUSB)
	$(PY) -m pip install --upgrade pip
	$(PY) -m pip install -e '.[dev]'
	@$(PY) -c 'import pyrealsense2' || { \
		echo "error: pyrealsense2 is installed but does not import (is libusb-1.0 installed?)" >&2; exit 1; }
	touch $(STAMP)

install: $(STAMP)

system-deps:
	@$(INSTALL_LIBUSB)

test: $(STAMP)
	$(PY) -m pytest -q

demo: $(STAMP)
	$(VENV)/bin/isr-teleop demo

# The quick benchmarks; bench_record.py (about 20 min) and bench_offline.py are run by hand.
bench: $(STAMP)
	$(PY) benchmarks/bench_isr.py
	$(PY) benchmarks/bench_drivers.py

clean:
	rm -rf $(VENV) build *.egg-info
