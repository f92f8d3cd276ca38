# One place that knows how to set the project up. The README's two commands call it.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install demo test lint bench clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	# The CPU wheel first: a looser torch request would pull a multi-GB CUDA build.
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

# The main job until the planner service exists: the shipped HDWDRL policy on the paper's
# mission, next to the lower bound and the best reference planner.
demo: $(STAMP)
	$(BIN)/planner bound --mission missions/paper-default.toml
	$(BIN)/planner evaluate --mission missions/paper-default.toml --method hdwdrl --episodes 100 --seed 2026
	$(BIN)/planner evaluate --mission missions/paper-default.toml --method lawnmower --episodes 100 --seed 2026

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/pytest -q

lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP)
	$(BIN)/planner bench env --mission missions/paper-default.toml

clean:
	rm -rf $(VENV)
