# cao-sweep: every target installs what it needs into .venv first.
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
export OPENBLAS_NUM_THREADS ?= 1
export MKL_NUM_THREADS ?= 1
export NUMBA_CACHE_DIR ?= $(CURDIR)/.cache/numba

.PHONY: install test test-all test-slow run report paper paper-quick bench peer lint clean \
        validate-analytic

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "need $(PYTHON) on PATH (set PYTHON=...)"; exit 1; }
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	@touch $(STAMP)

install: $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q

test-all: $(STAMP)
	CAOSWEEP_SLOW=1 $(PY) -m pytest -q

test-slow: $(STAMP)
	CAOSWEEP_SLOW=1 $(PY) -m pytest -q -m slow

run: $(STAMP)
	$(VENV)/bin/cao-sweep run --jobs 2
	@if $(VENV)/bin/cao-sweep --help | grep -q " report "; then \
		$(VENV)/bin/cao-sweep report results/default.h5; fi

report: $(STAMP)
	$(VENV)/bin/cao-sweep report results/default.h5

PAPER_SPECS := paper-split-ratio paper-joint-gains paper-wfe-contrast paper-proxima-slow-stage2 \
               paper-optical-gains paper-speckle

# The paper's sweeps at its run lengths (10 s jobs): about two days on two cores; resumable
# (run `make paper` again after an interruption and finished jobs are skipped).
paper: $(STAMP)
	@for s in $(PAPER_SPECS); do $(VENV)/bin/cao-sweep run sweeps/$$s.toml --jobs 2 || exit 1; done
	@for s in $(PAPER_SPECS); do $(VENV)/bin/cao-sweep report results/$$s.h5 || exit 1; done

# The same specs with 0.3 s jobs and coarser grids (sweeps/quick/): well under an hour.
paper-quick: $(STAMP)
	@for s in $(PAPER_SPECS); do $(VENV)/bin/cao-sweep run sweeps/quick/$$s.toml --jobs 2 || exit 1; done
	@for s in $(PAPER_SPECS); do $(VENV)/bin/cao-sweep report results/$$s-quick.h5 || exit 1; done

bench: $(STAMP)
	$(PY) benchmarks/run.py
	$(PY) benchmarks/throughput.py

# The analytic tier against the physical path (docs/ANALYTIC.md): the issue's grid (24 cases,
# 2-s physical runs: hours on two cores; the physical runs are stored in
# results/analytic_vs_physical.json and reused, so a re-run computes only what is missing).
validate-analytic: $(STAMP)
	$(PY) benchmarks/analytic_vs_physical.py --grid full --duration 2 --burn-in 0.1 --markdown

# cao-sweep beside a peer code (OOPAO) on the same configuration: stage 1 alone and the CAO at
# I = 5, r0 = 0.157 m, grey 80/20, gains 0.5/0.5 (docs/VALIDATION.md).  Its own venv, so the
# peer's dependencies never reach .venv or `make test`; tens of minutes on two cores.
PEER_VENV  := .venv-peer
PEER_STAMP := $(PEER_VENV)/.installed
$(PEER_STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "need $(PYTHON) on PATH (set PYTHON=...)"; exit 1; }
	$(PYTHON) -m venv $(PEER_VENV)
	$(PEER_VENV)/bin/python -m pip install -q --upgrade pip
	$(PEER_VENV)/bin/python -m pip install -q -e '.[peer]'
	@touch $(PEER_STAMP)

peer: $(PEER_STAMP)
	nice $(PEER_VENV)/bin/python benchmarks/peer/compare.py --stages 2 1 --duration 0.15 \
		--burn-in 0.05 --json results/peer/cao-I5-r0157.json

lint: $(STAMP)
	$(VENV)/bin/ruff check caosweep tests benchmarks

clean:
	rm -rf $(VENV) $(PEER_VENV) .cache .pytest_cache
