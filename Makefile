# Everything a new user needs: `make demo` and `make test` set up .venv on first use.
# The stamp depends on requirements.txt, constraints.txt and pyproject.toml, so a second run installs nothing,
# and a change of pins reinstalls exactly once.
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test bench addon render regress gui venv clean

venv: $(STAMP)

$(STAMP): requirements.txt constraints.txt pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --disable-pip-version-check -q -r requirements.txt -c constraints.txt
	$(PY) -m pip install --disable-pip-version-check -q --no-deps -e .
	@touch $(STAMP)

demo: $(STAMP)
	$(PY) scripts/demo.py

test: $(STAMP)
	$(PY) -m pytest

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
	rm -rf $(VENV) dist out .pytest_cache
