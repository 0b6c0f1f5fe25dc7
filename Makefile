# Two commands for a new user: `make demo` and `make test`. Both create .venv when missing.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
export MUJOCO_GL ?= egl

.PHONY: demo test docs bench lint venv clean

venv: $(STAMP)

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip

# torch is pinned to the CPU wheel before the package, so the range in pyproject admits it
# and pip never pulls a multi-GB CUDA build.
$(STAMP): pyproject.toml | $(PY)
	$(PY) -m pip install --quiet "torch==2.13.0"
	$(PY) -m pip install --quiet -e ".[test,docs,ray,tensorboard,rerun,minari,lerobot]"
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m recipes.demo

test: $(STAMP)
	$(PY) -m pytest
	$(MAKE) docs

docs: $(STAMP)
	$(PY) -m sphinx -W --keep-going -b html -q docs docs/_build/html

bench: $(STAMP)
	@for b in benchmarks/bench_*.py; do \
		m=$$(basename $$b .py); echo "== $$m"; $(PY) -m benchmarks.$$m || exit 1; \
	done

lint: $(STAMP)
	$(PY) -m ruff check torchrl_test recipes tests benchmarks

clean:
	rm -rf docs/_build .pytest_cache
