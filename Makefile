# Every target sets up .venv on first use (idempotent); .venv/bin/bldc is the CLI.
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
PKGS   := $(sort $(dir $(wildcard ros2_ws/src/*/setup.py)))
STAMP  := $(VENV)/.installed

.PHONY: setup demo test bench train clean

setup: $(STAMP)

$(STAMP): requirements.txt $(wildcard ros2_ws/src/*/setup.py)
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check -r requirements.txt
	$(PY) -m pip install -q --disable-pip-version-check --no-deps $(addprefix -e ,$(PKGS))
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/bldc demo

test: $(STAMP)
	$(PY) -m pytest -q tests

bench: $(STAMP)
	$(VENV)/bin/bldc bench sim

clean:
	rm -rf $(VENV) ros2_ws/build ros2_ws/install ros2_ws/log
