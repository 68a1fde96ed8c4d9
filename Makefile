# Two commands do all the set-up on a fresh machine: `make demo` and `make test`.
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

# python3.12 from PATH when it actually runs (a pyenv shim may exist without the version
# being selected), else the pyenv 3.12 interpreter these machines have.
PYTHON312 := $(shell \
	if python3.12 -c 'import sys' >/dev/null 2>&1; then command -v python3.12; \
	else ls -d $${PYENV_ROOT:-$$HOME/.pyenv}/versions/3.12*/bin/python3.12 2>/dev/null | sort -V | tail -n 1; fi)

.PHONY: test demo install bench clean

$(PY):
	@if [ -z "$(PYTHON312)" ]; then \
		echo "error: Python 3.12 not found (need python3.12 on PATH or a pyenv 3.12 install)" >&2; exit 1; fi
	$(PYTHON312) -m venv $(VENV)

$(STAMP): $(PY) pyproject.toml
	$(PY) -m pip install --upgrade pip
	$(PY) -m pip install -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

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
