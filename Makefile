# bellowpair: every target runs in the project's own virtualenv (.venv), created on demand.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
BP     := $(VENV)/bin/bellowpair
STAMP  := $(VENV)/.installed
# The install is editable: Python files are imported from the tree, an edit needs nothing.
# Only what builds the extension (its C sources, generated/) or the package's metadata asks
# for a reinstall (which rebuilds the extension).
SOURCES := pyproject.toml setup.py MANIFEST.in $(wildcard src/bellowpair/*.c \
           src/bellowpair/*.h generated/*)

.PHONY: install generate generate-check verify simulate test test-fast bench demo rig-demo experiments identify-demo sampled-check clean distclean

install: $(STAMP)

$(STAMP): $(SOURCES)
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip "setuptools>=68" wheel
	@rm -rf build/setuptools build/lib.* build/temp.* build/bdist.*
	$(PY) -m pip install --quiet --no-build-isolation --editable ".[test]"
	@touch $@

# Regenerate the C from model/ + codegen/, then rebuild the extension from it.
generate: install
	$(BP) generate --out generated
	@$(MAKE) --no-print-directory install

# Fail if the committed generated/ differs from a fresh generation.
generate-check: install
	$(BP) generate --check --out generated

# Machine-check Section III, as printed and as shipped; fails iff a shipped claim fails.
verify: install
	$(BP) verify --out build

simulate: install
	$(BP) simulate --out build/sim

# Everything (CI's command), on TEST_WORKERS processes: the real-time tests mostly wait on the
# emulators' clocks, so more workers than cores (tests sharing an expensive fixture stay on one).
# Two passes: the real-time tests (wall-clock deadlines: a 0.75 s watchdog, emulators computing
# their physics in real time in the test process) run after the rest, one per core, so that
# they never share the cores with the CPU-bound ones (exact proofs, compilers, simulated-time
# rigs) or crowd each other.  Measured on the 2-core machine: beside the CPU-bound tests, or
# four at a time, a pty host loop missed its watchdog in about one run in three (a stall of
# 0.6-1.7 s); two at a time, none in repeated runs.
TEST_WORKERS ?= 4
REALTIME_WORKERS ?= 2
test: install
	$(VENV)/bin/pytest -n $(TEST_WORKERS) --dist loadgroup -m "not realtime"
	$(VENV)/bin/pytest -n $(REALTIME_WORKERS) --dist loadgroup -m realtime

# The edit loop (under a minute): no real-time, subprocess or slow tests (tests/conftest.py).
test-fast: install
	$(VENV)/bin/pytest --fast -n 2 --dist loadgroup

# Benchmarks: never part of `make test` (tests do not assert on timing).
bench: install
	$(BP) bench --out build/bench.json

demo: generate verify simulate

# The emulator on real pseudo-terminals and the host loop against it, real time (< 60 s loop).
rig-demo: install
	$(BP) rig-demo --out build/rig

# Section IV-B on the emulator, faster than real time (a few minutes at most).
experiments: install
	$(BP) experiments --out build/experiments

clean:
	rm -rf build dist *.egg-info .pytest_cache .hypothesis
	rm -f $(STAMP)

distclean: clean
	rm -rf $(VENV)

# The sampled-loop prediction (bellowpair tuning) against the emulated rig: 27 points over
# k_U, rate, gains and load, in simulated time on 2 processes (~2 min); docs/sampled.md.
# Identification on 5 emulated truths: excitation, fit, estimates against the truth, and the
# rig-demo closed loop (50 g) with the identified vs the nominal model, in simulated time on
# 2 processes (~4 min); exit 1 if a goal failed (build/identify/summary.md says which).
identify-demo: install
	$(BP) identify-demo --out build/identify

sampled-check: install
	$(BP) tuning --emulator-check build/sampled
