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
	$(VENV)/bin/bldc bench icl
	$(VENV)/bin/bldc bench ekf

# Reproduce the shipped transformer checkpoints from scratch (CPU; see docs/icl.md for timings)
train: $(STAMP)
	$(VENV)/bin/bldc train --config configs/icl_low.json --out runs/icl_low.pt
	$(VENV)/bin/bldc icl tune-filter runs/icl_low.pt
	$(VENV)/bin/bldc icl ship runs/icl_low.pt --kind low
	$(VENV)/bin/bldc train --config configs/icl_high.json --out runs/icl_high.pt
	$(VENV)/bin/bldc icl tune-lock runs/icl_high.pt
	$(VENV)/bin/bldc icl ship runs/icl_high.pt --kind high

clean:
	rm -rf $(VENV) ros2_ws/build ros2_ws/install ros2_ws/log
