# The two commands of the README. Each creates or refreshes .venv and installs
# what it needs (the package with its tools and test extras, editable).
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp

.PHONY: demo test test-slow test-socketcan install clean c-toolchain

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[tools,test]'
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m hil run --tree trees/clutch.npz --profile clutch-typical --clock realtime --out out/demo

# the default suite on every core (pytest-xdist; a module's tests stay on one worker so its
# fixtures are built once); the tree builds marked slow run in test-slow (CI runs both)
PYTEST := $(PY) -m pytest -q -n auto --dist loadfile

test: $(STAMP)
	$(PYTEST) -m 'not slow'

test-slow: $(STAMP)
	$(PYTEST) -m slow

# the C toolchain of the ECU checks in tests/test_export_c.py (Debian packages; CI runs it)
c-toolchain:
	scripts/install-c-toolchain.sh

# SocketCAN tests on a real vcan0 inside a throw-away VM (this kernel has no CAN).
VCAN_VM ?= ../shared/vcan-vm/run-in-vcan-vm.sh
test-socketcan: $(STAMP)
	@if [ -x "$(VCAN_VM)" ]; then \
	  "$(VCAN_VM)" $(PY) -m pytest -q -m socketcan tests/; \
	else \
	  echo "test-socketcan: skipped: $(VCAN_VM) not found (set VCAN_VM=..., or run"; \
	  echo "  '$(PY) -m pytest -m socketcan tests/' on a Linux machine with vcan0 up)"; \
	fi

clean:
	rm -rf $(VENV) out build *.egg-info
