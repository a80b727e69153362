# Bus Eco-CACC pipeline. `make help` lists the targets.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
VENV_STAMP := $(VENV)/.installed-$(shell cat requirements.lock pyproject.toml | cksum | cut -d' ' -f1)

RAW_DIR ?=
DB ?= data_clean/warehouse.duckdb
REPORTS_DIR ?= reports
CONFIG ?=
# each job reads its own parameters: CONFIG for the one job a target runs, or these
CALIBRATE_CONFIG ?=
STUDY_CONFIG ?=
ECO_CACC_CONFIG ?=
config_arg = $(if $(1),--config $(1))
# checked when the Makefile is read, so that no job runs (not even with make -k)
ifneq ($(and $(filter all,$(MAKECMDGOALS)),$(CONFIG)),)
$(error make all: CONFIG holds one job's parameters; give CALIBRATE_CONFIG, STUDY_CONFIG and ECO_CACC_CONFIG (one TOML per job) instead)
endif
ROWS ?= 10M
# test processes (pytest-xdist): one per core; TEST_WORKERS=0 runs the suite in this process
TEST_WORKERS ?= auto
DIRS = --db $(DB) --reports-dir $(REPORTS_DIR)
JOB_ARGS = $(if $(RAW_DIR),--raw-dir $(RAW_DIR)) $(DIRS)

.DEFAULT_GOAL := help
.PHONY: help all setup calibrate study-report eco-cacc sample-data test lint bench clean

help: ## List the targets
	@grep -E '^[a-zA-Z_-]+:.*## ' $(MAKEFILE_LIST) | awk -F':.*## ' '{printf "  %-14s %s\n", $$1, $$2}'
	@echo "  Variables: RAW_DIR=dir DB=file REPORTS_DIR=dir CONFIG=file.toml ROWS=10M (bench);"
	@echo "  for 'all': CALIBRATE_CONFIG, STUDY_CONFIG, ECO_CACC_CONFIG (one TOML per job)"

$(VENV_STAMP): requirements.lock pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install --quiet --disable-pip-version-check -r requirements.lock
	rm -f $(VENV)/.installed-*
	touch $@

setup: $(VENV_STAMP) ## Create .venv with the locked dependencies

all: calibrate study-report eco-cacc ## Run every job on data_raw/ (or the bundled sample)
# when calibrate runs in the same make (`make -jN all`, `make -j2 calibrate eco-cacc`), the
# jobs that read its models wait for it: eco-cacc would calibrate beside it, the study fall
# back to the published coefficients
eco-cacc study-report: | $(if $(filter all calibrate,$(MAKECMDGOALS)),calibrate)

calibrate: $(VENV_STAMP) ## Calibrate the fuel models (RAW_DIR, DB, REPORTS_DIR, CONFIG)
	$(PY) -m pipeline calibrate $(JOB_ARGS) $(call config_arg,$(or $(CALIBRATE_CONFIG),$(CONFIG)))

study-report: $(VENV_STAMP) ## Analyse the driving-simulator study (RAW_DIR, DB, REPORTS_DIR, CONFIG)
	$(PY) -m pipeline study-report $(JOB_ARGS) $(call config_arg,$(or $(STUDY_CONFIG),$(CONFIG)))

eco-cacc: $(VENV_STAMP) ## Evaluate the Eco-CACC advisor on the calibrated models (DB, REPORTS_DIR, CONFIG; RAW_DIR calibrates it first)
	$(if $(RAW_DIR),$(PY) -m pipeline calibrate --raw-dir $(RAW_DIR) $(DIRS) $(call config_arg,$(CALIBRATE_CONFIG)) &&) $(PY) -m pipeline eco-cacc $(DIRS) $(call config_arg,$(or $(ECO_CACC_CONFIG),$(CONFIG)))

sample-data: $(VENV_STAMP) ## (Re)write the synthetic sample data into data_sample/
	$(PY) -m pipeline sample-data

test: $(VENV_STAMP) ## Run the test suite (TEST_WORKERS processes, default one per core)
	$(PY) -m pytest -n $(TEST_WORKERS)

lint: $(VENV_STAMP) ## Lint with ruff
	$(VENV)/bin/ruff check .

bench: $(VENV_STAMP) ## Benchmarks (not tests): eco-cacc throughput; the fleet bench and one batch's step costs at ROWS=10M
	$(PY) bench/bench_eco_cacc.py
	$(PY) bench/bench_fleet.py --rows $(ROWS)
	$(PY) bench/batch_costs.py --rows $(ROWS)

clean: ## Remove generated data, warehouse and reports (never data_raw/)
	rm -rf data_sample data_clean/* reports/* .pytest_cache
	touch data_clean/.gitkeep reports/.gitkeep
