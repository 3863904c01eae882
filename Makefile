# roboseek-ms: the README's two commands are `make demo` and `make test`; both run `setup` first.
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python

.PHONY: setup system python check demo test test-full test-fast bench clean

setup: system python check

system:
	@bash scripts/setup_system.sh

python:
	@bash scripts/setup_python.sh

# ends the set-up: SAPIEN must find a render device (Mesa's lavapipe on CPU machines)
check:
	@$(PY) -m roboseek_ms.cli check

# reach videos of both robots, then the RoboSeek pipeline on Drawer Placing under the boundary
# (IK reacher; runs/demo: packages, CEM histories, attention.json, evaluations, videos, report.json)
demo: setup
	$(PY) -m roboseek_ms.cli demo --out-dir videos --report videos/demo_report.json
	$(PY) -m roboseek_ms.cli pipeline --task DrawerPlacing --robot kinova_gen3 --no-finetune --out runs/demo

test: setup
	$(PY) -m pytest -q

# the suite plus every task's 20-seed scripted solution (about 15 minutes more)
test-full: setup
	ROBOSEEK_FULL=1 $(PY) -m pytest -q

test-fast: setup
	$(PY) -m pytest -q -m "not slow and not render"

bench: setup
	$(PY) bench/sim_throughput.py

clean:
	rm -rf videos runs/demo .pytest_cache
