# `make run` and `make test` set everything up on first call (system packages,
# .venv, torch, bvcf) and skip that on later calls.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.bvcf-setup-done
RUN_DIR ?= runs/train

.PHONY: run first-run test bench gpu-check web evaluate reproduce setup clean

$(STAMP): pyproject.toml scripts/setup.sh
	VENV=$(VENV) bash scripts/setup.sh
	touch $(STAMP)

setup: $(STAMP)

run: $(STAMP)
	$(PY) -m bvcf.train --resume --run-dir $(RUN_DIR)
	$(PY) -m bvcf.evaluate --quick --methods bvcf ibvs --runs $(RUN_DIR) --out $(RUN_DIR)/evaluation

first-run: $(STAMP)
	$(PY) -m bvcf.first_run --run-dir runs/first_run

test: $(STAMP)
	$(PY) -m pytest -q --durations=15 tests

bench: $(STAMP)
	$(PY) -m bvcf.bench

gpu-check: $(STAMP)
	PY=$(PY) bash scripts/gpu_check.sh

evaluate: $(STAMP)
	$(PY) -m bvcf.evaluate --runs runs --out runs/evaluation

reproduce: $(STAMP)
	$(PY) -m bvcf.reproduce

web: $(STAMP)
	$(PY) -m bvcf.web --runs runs

clean:
	rm -rf $(VENV) runs
