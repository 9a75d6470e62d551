# Two commands do all of the set-up on a fresh machine: `make demo` and `make test`.
PYTHON ?= $(shell command -v python3.11 || echo $(HOME)/.pyenv/versions/3.11.7/bin/python3.11)
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
# Keep Blender's first-run files out of the home folder.
export BLENDER_USER_RESOURCES ?= $(CURDIR)/.blender-user

.PHONY: setup test stress demo bench clean fuzz-service

setup: $(STAMP)

$(STAMP): requirements.lock .ci/system-packages
	bash .ci/system-packages
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip==23.2.1
	$(PY) -m pip install --quiet --only-binary :all: -r requirements.lock
	touch $(STAMP)

# Two workers, one test file each at a time (module fixtures render once): the suite is half
# Python-bound scene building and tracing, which one process cannot overlap with the renders.
# The numba kernel is compiled into its cache first, once, not in each worker that blends.
test: $(STAMP)
	$(PY) -m trainer.learn.fastinfer
	$(PY) -m pytest -n 2 --dist loadfile

# make test RUNS times in a fresh clone, with LOAD=1 while busy loops keep every core busy.
RUNS ?= 5
LOAD ?= 0
stress:
	bash tests/stress.sh $(if $(filter 1,$(LOAD)),--load) $(RUNS)

# The main job: headless render-and-blend of a bundled scene with the bundled default model.
DEMO_SCENE ?= blend_files/caustic_sphere.blend
DEMO_TIME  ?= 4
DEMO_OUT   ?= out/demo
# DEMO_RES=1280x720 renders a production frame instead of the scene's own 64x64.
DEMO_RES   ?=
demo: $(STAMP)
	$(PY) addon/batch.py $(DEMO_SCENE) --time $(DEMO_TIME) --model addon/models/default.npz --out $(DEMO_OUT) \
		$(if $(DEMO_RES),--resolution $(DEMO_RES))

# Property-based fuzzing of the service and the command line: 10,000 examples per input kind
# (make test runs the same properties with a fixed seed and a few examples each).
fuzz-service: $(STAMP)
	AUTOBLEND_FUZZ_EXAMPLES=10000 nice -n 10 $(PY) -m pytest tests/test_fuzz.py -q

bench: $(STAMP)
	$(PY) -m trainer bench
	$(PY) -m bench.blender
	$(PY) -m addon.bench

clean:
	rm -rf $(VENV) .blender-user .pytest_cache build out bench-out
