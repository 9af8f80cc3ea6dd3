# Two commands do all set-up on a fresh clone: `make run` and `make test`.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
YOLO_VENV ?= .venv-yolo
YOLO_STAMP := $(YOLO_VENV)/.installed
DURATION ?=
export PYTHONPATH := $(CURDIR)
export PIP_DISABLE_PIP_VERSION_CHECK := 1

.PHONY: run test venv compose-check bench-motion bench-conformal bench-ood bench-pipeline bench-shield bench-latency bench-faults bench-single-view bench-pose2d venv-yolo clean

$(STAMP): requirements.txt requirements-dev.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q -r requirements-dev.txt
	touch $(STAMP)

venv: $(STAMP)

## make run [DURATION=30]: router + camera + pose2d + motion + shield on loopback, renders out/run.mp4
run: $(STAMP)
	$(PY) -m services $(if $(DURATION),--duration $(DURATION))

## make test: offline compose validation, the whole test suite, and the YOLO26 backend's tests in
## their own venv (the real 2D backend is tested, not only the simulator)
test: $(STAMP) $(YOLO_STAMP) compose-check
	$(PY) -m pytest -q -p no:cacheprovider tests
	YOLO_OFFLINE=1 YOLO_CONFIG_DIR=$(CURDIR)/out/ultralytics $(YOLO_VENV)/bin/python -m pytest -q -p no:cacheprovider tests/pose2d/test_yolo_sigma.py tests/pose2d/test_slu_2d.py tests/pose2d/test_yolo_service.py

compose-check: $(STAMP)
	$(VENV)/bin/check-jsonschema --builtin-schema vendor.compose-spec compose.yaml deploy/compose.cameras.yaml
	$(VENV)/bin/docker-compose -f compose.yaml config --quiet
	$(VENV)/bin/docker-compose -f compose.yaml -f deploy/compose.cameras.yaml --profile viewer config --quiet

# Benchmarks: each prints our figures beside the baselines and writes bench/results/<name>.json.
bench-motion: $(STAMP)
	$(PY) -m bench.bench_motion

bench-conformal: $(STAMP)
	$(PY) -m bench.bench_conformal

bench-ood: $(STAMP)
	$(PY) -m bench.bench_ood

bench-pipeline: $(STAMP)
	$(PY) -m bench.bench_pipeline

bench-shield: $(STAMP)
	$(PY) -m bench.bench_shield

bench-latency: $(STAMP)
	$(PY) -m bench.bench_latency

bench-faults: $(STAMP)
	$(PY) -m bench.bench_faults

bench-single-view: $(STAMP)
	$(PY) -m bench.bench_single_view

# Optional YOLO26-pose extra in its own venv (CUDA torch 2.14.1, ~5.5 GB; ~4 min from local wheels).
$(YOLO_STAMP): requirements-yolo.txt requirements-yolo-nodeps.txt
	@free_kb=$$(df -Pk . | awk 'NR==2 {print $$4}'); if [ "$$free_kb" -lt 6500000 ]; then \
	  echo "make: $(YOLO_VENV) needs ~6.5 GB of free disk (CUDA torch 2.14.1); only $$((free_kb / 1024)) MB free here" >&2; exit 1; fi
	test -x $(YOLO_VENV)/bin/python || $(PYTHON) -m venv $(YOLO_VENV)
	$(YOLO_VENV)/bin/pip install -q -r requirements-yolo.txt
	$(YOLO_VENV)/bin/pip install -q --no-deps -r requirements-yolo-nodeps.txt
	touch $(YOLO_STAMP)

venv-yolo: $(YOLO_STAMP)

## make bench-pose2d: YOLO26-pose latency (stock vs sigma), 3D coverage raw vs calibrated, two-person tracking
bench-pose2d: $(YOLO_STAMP)
	YOLO_OFFLINE=1 YOLO_CONFIG_DIR=$(CURDIR)/out/ultralytics $(YOLO_VENV)/bin/python -m bench.bench_pose2d

clean:
	rm -rf out runs .pytest_cache
