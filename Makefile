# lsctl: `make demo` and `make test` each set up .venv/ first.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed

.PHONY: demo test bench lint venv clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev,dask]'
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/lsctl demo

# Two workers on CI's 2 cores (a third was no faster, 18 CPU-min in 11.5 min of wall
# time, and made the end-to-end tests' timing flakier). tests/conftest.py groups the
# tests by module (those of a shared stack or wheel together; a long module's tests by
# test or by module fixture), queues the slowest groups first and re-runs a "wallclock"
# test (a real-time target, seconds of margin) up to twice. Then the "realtime" ones
# (ms latencies, lateness, CPU budgets) alone, one after another.
test: $(STAMP)
	$(BIN)/python -m pytest -q -m 'not realtime' -n 2 --dist loadgroup --no-loadscope-reorder
	$(BIN)/python -m pytest -q -m realtime --reruns 2 --reruns-delay 1

bench: $(STAMP)
	$(BIN)/python -m bench

lint: $(STAMP)
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) build *.egg-info
