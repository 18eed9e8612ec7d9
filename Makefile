# Set-up and the two everyday commands. Both create .venv themselves.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo test test-deps test-nuscenes test-ray clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	# the CPU build of PyTorch first, so nothing later pulls a CUDA build
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

demo: setup
	$(BIN)/prismad demo --out runs/demo

# Two pytest-xdist workers: the suite's time is mostly ONNX tracing, one Python thread each, so
# two modules trace side by side (tests/conftest.py keeps a module on one worker).
TEST_WORKERS ?= 2

# The import contract first (pyproject.toml [tool.importlinter]; docs/ARCHITECTURE.md, "Layers").
# The nuScenes venv (a separate directory, ~2 min of pip) is built while the main suite runs;
# its log is printed only when that build fails.
test: setup test-deps
	$(BIN)/lint-imports
	@mkdir -p runs
	$(MAKE) --no-print-directory $(NSTAMP) > runs/venv-nuscenes-build.log 2>&1 & nv=$$!; \
	$(BIN)/python -m pytest tests --ignore=tests/nuscenes -m "not ray" -n $(TEST_WORKERS) --dist loadgroup -rs; \
	rc=$$?; if ! wait $$nv; then cat runs/venv-nuscenes-build.log; echo "the nuScenes venv did not build"; exit 1; fi; \
	exit $$rc
	$(MAKE) test-nuscenes
	$(MAKE) test-ray

# The sequence-store tests start a real redis-server (Debian's package) on a loopback port;
# without the binary they are skipped, saying so. Installed here where apt-get can.
test-deps:
	command -v redis-server >/dev/null 2>&1 || \
	  (apt-get update -qq && apt-get install -y -qq redis-server) >/dev/null 2>&1 || \
	  echo "redis-server not installed: the Redis sequence-store tests will be skipped"

# Ray Serve (the 'ray' extra, ~350 MB) goes into .venv only for this target: 2 replicas on a
# shared Redis, sequences over HTTP, a replica killed mid-run (tests/test_serving_ray.py).
RSTAMP := $(VENV)/.ray-installed

$(RSTAMP): $(STAMP)
	$(BIN)/pip install --quiet -e '.[ray]'
	touch $(RSTAMP)

test-ray: $(RSTAMP) test-deps
	$(BIN)/python -m pytest tests/test_serving_ray.py -m ray

# nuScenes tests in their own venv: nuscenes-devkit pins numpy < 2 and some of its releases pull
# the full opencv-python (its import needs libGL, absent on a fresh Debian, and it clashes with
# the headless build), so the extra stays out of .venv. A full opencv-python is swapped for the
# headless one; the import check below fails the build early if that did not work.
NVENV := .venv-nuscenes
NBIN := $(NVENV)/bin
NSTAMP := $(NVENV)/.installed

$(NSTAMP): pyproject.toml
	$(PY) -m venv $(NVENV)
	$(NBIN)/pip install --quiet --upgrade pip
	$(NBIN)/pip install --quiet torch==2.13.0
	$(NBIN)/pip install --quiet -e '.[nuscenes]' pytest
	if $(NBIN)/pip show opencv-python >/dev/null 2>&1; then \
	  $(NBIN)/pip uninstall --quiet -y opencv-python && \
	  $(NBIN)/pip install --quiet --force-reinstall --no-deps opencv-python-headless; fi
	$(NBIN)/python -c "import cv2, nuscenes.nuscenes, nuscenes.map_expansion.map_api, nuscenes.can_bus.can_bus_api"
	touch $(NSTAMP)

test-nuscenes: $(NSTAMP)
	PRISMAD_NUSCENES_TESTS=1 $(NBIN)/python -m pytest tests/nuscenes

clean:
	rm -rf $(VENV) $(NVENV) runs
