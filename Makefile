# The two commands of the README. Each creates or refreshes .venv and installs
# what it needs (the package with its tools and test extras, editable).
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp

.PHONY: demo test test-socketcan install clean

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[tools,test]'
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m hil run --tree trees/clutch.npz --profile clutch-typical --clock realtime --out out/demo

test: $(STAMP)
	$(PY) -m pytest -q

# SocketCAN tests on a real vcan0 inside a throw-away VM (this kernel has no CAN).
test-socketcan: $(STAMP)
	../shared/vcan-vm/run-in-vcan-vm.sh $(PY) -m pytest -q -m socketcan tests/

clean:
	rm -rf $(VENV) out build *.egg-info
