# One place that knows how to set the project up. The README's two commands call it.
PY ?= python3
# Extra index for the torch wheel; empty here, where the CPU wheel lies on disk. Elsewhere:
#   make TORCH_INDEX=https://download.pytorch.org/whl/cpu test
TORCH_INDEX ?=
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install demo test test-serial test-loaded test-firmware chaos chaos-loaded lint bench clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	# The CPU wheel first: a looser torch request would pull a multi-GB CUDA build.
	$(BIN)/pip install --quiet torch==2.13.0 $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX))
	$(BIN)/pip install --quiet -e '.[dev]'
	# MAVProxy for the ground-station test, without its GUI stack (OpenCV, VTK): its console needs none.
	$(BIN)/pip install --quiet --no-deps MAVProxy==1.8.75 pynmeagps pyserial
	touch $(STAMP)

install: $(STAMP)

# The main job: simulator (software UAVs on MAVLink, users and channel on zenoh), telemetry
# bridge and the planner service with the shipped HDWDRL policy, on the paper's mission at 50x.
demo: $(STAMP)
	$(BIN)/planner demo --mission missions/paper-default.toml --out runs/demo

# Lint, then the suite on three workers (pytest-xdist; most tests wait on missions flown in
# simulated time, not on the two cores): about 12 instead of 25 minutes here. The
# modules that share loopback ports stay together on one worker, in order, and so does each
# module on ports of its own (tests/conftest.py: worker_scope). `make test-serial` runs it on
# one (docs/BENCHMARKS.md, "The suite on two workers").
test: lint
	$(BIN)/pytest -q -n 3

test-serial: lint
	$(BIN)/pytest -q

# The service against real autopilot firmware (docs/AUTOPILOTS.md, "Real firmware"): SITL=folder
# holding ardupilot/arducopter and px4/run.sh, else HDWDRL_ARDUPILOT_SITL / HDWDRL_PX4_SITL as set;
# the tests of a firmware that is not there skip, saying what to set.
SITL ?=
FIRMWARE_TESTS = tests/test_firmware_errors.py tests/test_firmware_conformance.py tests/test_firmware_missions.py
test-firmware: $(STAMP)
	$(if $(SITL),HDWDRL_ARDUPILOT_SITL=$(SITL)/ardupilot HDWDRL_PX4_SITL=$(SITL)/px4) $(BIN)/pytest -q -rs $(FIRMWARE_TESTS)

# The fault suite alone (issue 12): forged status, frozen and dead simulator, floods, auth, soak.
CHAOS_TESTS = tests/test_chaos.py tests/test_chaos_cli.py tests/test_vehicle_protocol.py
chaos: $(STAMP)
	$(BIN)/pytest -q $(CHAOS_TESTS)

# The suite on a busy machine: LOADED_BUSY busy-loop processes (default 2) beside it for the
# whole run, LOADED_RUNS times in a row (3 for the issue's bar); the loops are stopped however
# the run ends.
# LOADED_TESTS picks the tests (default: all), LOADED_WORKERS the pytest-xdist workers (2, as
# `make test`; 0: none); `make chaos-loaded` is the fault suite so, on one process (CI).
LOADED_BUSY ?= 2
LOADED_RUNS ?= 1
LOADED_TESTS ?=
LOADED_WORKERS ?= 2
test-loaded: $(STAMP)
	@pids=""; for i in $$(seq $(LOADED_BUSY)); do $(PY) -c 'while True: pass' & pids="$$pids $$!"; done; \
	trap "kill $$pids 2>/dev/null" EXIT INT TERM; \
	for i in $$(seq $(LOADED_RUNS)); do echo "loaded run $$i/$(LOADED_RUNS)"; \
	  $(BIN)/pytest -q -n $(LOADED_WORKERS) $(LOADED_TESTS) || exit 1; done

chaos-loaded:
	$(MAKE) test-loaded LOADED_TESTS="$(CHAOS_TESTS)" LOADED_WORKERS=0

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

bench: $(STAMP)
	$(BIN)/planner bench env --mission missions/paper-default.toml

clean:
	rm -rf $(VENV)
