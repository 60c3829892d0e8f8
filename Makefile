# Every target creates .venv if missing; torch is pinned first so that its pinned build is used.
# Where the pip index serves CUDA wheels, `make venv TORCH_INDEX=https://download.pytorch.org/whl/cpu` takes the
# CPU-only build instead (several GB less).
PY ?= python3
TORCH_INDEX ?=
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: venv test test-ray quickstart lint docs clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/pip install torch==2.13.0 $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX))
	$(BIN)/pip install -e ".[dev,ray]"
	touch $(STAMP)

venv: $(STAMP)

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy
	MPLBACKEND=Agg SDL_VIDEODRIVER=dummy $(BIN)/python -m pytest -q

# The Ray backend's tests (tests/test_ray.py): a local Ray with 2 CPUs, a few minutes on 2 cores.
test-ray: $(STAMP)
	MPLBACKEND=Agg SDL_VIDEODRIVER=dummy $(BIN)/python -m pytest -q -m ray tests/test_ray.py

quickstart: $(STAMP)
	MPLBACKEND=Agg SDL_VIDEODRIVER=dummy $(BIN)/python -m compact_agent.quickstart

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy

# The mkdocs site, strict: a broken link or anchor, or a docs/ page missing from mkdocs.yml's nav, fails.
docs: $(STAMP)
	$(BIN)/mkdocs build --strict --site-dir site

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache site
