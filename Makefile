# Everything runs inside .venv, created and installed on first use.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
CONFIG ?= configs/quick.yaml
export MUJOCO_GL ?= egl
# One torch thread unless you say otherwise (make fit OMP_NUM_THREADS=8): these small convolutions
# gain little from more, and on a shared 2-core machine 2 threads can run far slower than 1.
export OMP_NUM_THREADS ?= 1

.PHONY: demo fit imitate test test-all lint format simulate benchmark gpu-check tensorboard clean

$(STAMP): setup.cfg pyproject.toml constraints.txt
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints.txt torch==2.13.0
	$(PY) -m pip install -q -c constraints.txt -e ".[dev]"
	touch $(STAMP)

demo: $(STAMP)  ## a few minutes: a small model on 4 primitives that visibly learns, then its ERS scores
	$(PY) scripts/fit.py --config configs/demo.yaml

imitate: $(STAMP)  ## about a minute: the shipped make-fit network imitates a demonstrator live in MuJoCo -> imitation/quick/
	$(PY) -m pvmdnn.commands.imitate --pretrained quick --random 1 --seed 7 --out imitation/quick

fit: $(STAMP)  ## train with configs/quick.yaml (CONFIG=... to change)
	@echo "make fit: $(CONFIG): simulate the data, train, then trainer.test (ERS scores on the held-out test draws)."
	@echo "  With configs/quick.yaml on a 2-core CPU: about 21 min for the data and the 640 epochs, 26 for trainer.test."
	@echo "  The same network, trained: --pretrained quick (pvmdnn-test, pvmdnn-ers, pvmdnn-report, pvmdnn-imitate)."
	$(PY) scripts/fit.py --config $(CONFIG)

test: $(STAMP)  ## the default (fast) test suite
	OMP_NUM_THREADS=1 $(PY) -m pytest -q

test-all: $(STAMP)  ## every test, the slow ones included
	OMP_NUM_THREADS=1 $(PY) -m pytest -q -m ""

lint: $(STAMP)
	$(VENV)/bin/ruff check . && $(VENV)/bin/ruff format --check .

format: $(STAMP)
	$(VENV)/bin/ruff format . && $(VENV)/bin/ruff check --fix .

simulate: $(STAMP)  ## simulate the MuJoCo primitives and write a contact sheet + GIFs
	$(PY) scripts/simulate.py --config $(CONFIG)

benchmark: $(STAMP)
	$(PY) scripts/benchmark.py --out benchmarks/results.json

gpu-check: $(STAMP)  ## on a CUDA machine: the equivalence tests and the benchmark on the GPU (JSON in benchmarks/gpu_check/)
	bash benchmarks/gpu_check.sh

tensorboard: $(STAMP)
	$(VENV)/bin/tensorboard --logdir runs

clean:
	rm -rf $(VENV) runs lightning_logs .pytest_cache
