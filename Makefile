# Everything a new user needs: `make demo` and `make test` set up .venv on first use.
# The stamp depends on requirements.txt, constraints.txt and pyproject.toml, so a second run installs nothing,
# and a change of pins reinstalls exactly once.
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test test-compat compat-venvs bench addon render regress gui venv clean

venv: $(STAMP)

$(STAMP): requirements.txt constraints.txt pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --disable-pip-version-check -q -r requirements.txt -c constraints.txt
	$(PY) -m pip install --disable-pip-version-check -q --no-deps -e .
	@touch $(STAMP)

demo: $(STAMP)
	$(PY) scripts/demo.py

test: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m pytest

# The suite under the older LTS versions too: one venv per version (.venv-4.2, .venv-4.5), pinned by
# requirements-X.txt and constraints-X.txt, cached by a stamp like .venv's. Every version runs even when
# one fails; the status is non-zero if any failed. DQSKIN_COMPAT_SUITE=1: each suite checks its own
# version's scripts only (tests/test_versions.py), so nothing runs twice.
# The farm's real OpenJD runs (marked slow: orchestration of the same scripts, minutes each) run once,
# under 5.0 in `make test`; every other test runs under each version. Each test file runs in a pytest
# process of its own (tests/run_by_file.py): bpy 4.2.23 segfaults at random late in a long process.
COMPAT := 4.2 4.5

compat-venvs: $(foreach v,$(COMPAT),.venv-$(v)/.installed)

.venv-%/.installed: requirements-%.txt constraints-%.txt pyproject.toml
	@test -x .venv-$*/bin/python || $(PYTHON) -m venv .venv-$*
	.venv-$*/bin/python -m pip install --disable-pip-version-check -q -r requirements-$*.txt -c constraints-$*.txt
	.venv-$*/bin/python -m pip install --disable-pip-version-check -q --no-deps -e .
	@touch $@

test-compat: compat-venvs
	@failed=""; for v in $(COMPAT); do \
	  echo "== the test suite under bpy $$v (.venv-$$v)"; \
	  DQSKIN_COMPAT_SUITE=1 .venv-$$v/bin/python tests/run_by_file.py -m 'not slow' || failed="$$failed $$v"; \
	done; \
	if [ -n "$$failed" ]; then echo "test-compat: failed under bpy$$failed"; exit 1; fi

bench: $(STAMP)
	$(PY) scripts/bench_motor.py
	$(PY) scripts/bench_skinning.py

render: $(STAMP)
	$(PY) scripts/render.py candy_wrapper --method compare

regress: $(STAMP)
	$(PY) scripts/regress.py

gui: $(STAMP)
	$(PY) scripts/gui_screenshot.py

addon: $(STAMP)
	$(PY) scripts/build_addon.py

clean:
	rm -rf $(VENV) $(foreach v,$(COMPAT),.venv-$(v)) dist out .pytest_cache
