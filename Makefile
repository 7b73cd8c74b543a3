# Each target bootstraps .venv from pyproject.toml on first use.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
EXTRAS  ?= dev

.PHONY: demo test lint bench sample-data clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[$(EXTRAS)]'
	touch $(STAMP)

# The dry run of the paper's hardware grid (18 trials), then its report. Replaces runs/demo.
demo: $(STAMP)
	rm -rf runs/demo
	$(BIN)/valve run protocols/paper-hardware.toml --sim --out runs/demo --yes
	$(BIN)/valve analyze runs/demo --out runs/demo/report

# The small sample session shipped in data/ (two short trials at 10 Hz, deterministic).
sample-data: $(STAMP)
	rm -rf data/sample
	$(BIN)/valve run protocols/paper-hardware.toml --sim --out data/sample --yes --limit 2 \
		--set "grid.tilt_y0_deg=[-15.0,15.0]" --set controller.rate_hz=10 --set controller.duration_s=20

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/pytest

lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP)
	$(BIN)/valve bench

clean:
	rm -rf $(VENV) runs .pytest_cache
