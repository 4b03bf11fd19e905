# The two commands: `make demo` and `make test`. Both create .venv on first use.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
PYTEST_ARGS ?=

.PHONY: demo test lint bench setup interfaces clean-venv

$(VENV)/bin/python:
	$(PYTHON) -m venv $(VENV)

# Reinstall only when the packaging changes (idempotent second run).
$(STAMP): setup.py setup.cfg package.xml | $(VENV)/bin/python
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[ros,dev]'
	touch $(STAMP)

# tf2_msgs / vision_msgs have no wheels: their Python type support (the subsets in interfaces/)
# is built with cmake + the rosidl generator wheels and installed into .venv (about 25 s the
# first time, 5 s when a definition changes; docs/ros_interfaces.md). Exit 3 = no cmake or
# compiler here: skipped, the node then runs without TF input and ~/output/detections.
IFACE_STAMP := $(VENV)/.interfaces
IFACE_SRC := tools/build_interfaces.sh interfaces/requirements.txt \
	$(wildcard interfaces/cmake/*.cmake interfaces/*/package.xml interfaces/*/CMakeLists.txt \
	interfaces/*/msg/*.msg)

$(IFACE_STAMP): $(IFACE_SRC) $(STAMP)
	tools/build_interfaces.sh $(VENV) --stamp $(IFACE_STAMP) || [ $$? -eq 3 ]

interfaces: $(IFACE_STAMP)

# The official nuscenes-devkit needs numpy < 2: it lives in its own environment, used only by
# the tests that compare our evaluator and converter against it.
DEVKIT := .venv-devkit
DEVKIT_STAMP := $(DEVKIT)/.installed

$(DEVKIT_STAMP):
	$(PYTHON) -m venv $(DEVKIT)
	$(DEVKIT)/bin/python -m pip install -q 'numpy<2' nuscenes-devkit
	touch $(DEVKIT_STAMP)

# colcon (the ROS 2 build tool) for the test that builds the package as a ROS 2 workspace
# would; colcon-core pins its own pytest plugins, so it gets its own environment too.
COLCON := .venv-colcon
COLCON_STAMP := $(COLCON)/.installed

$(COLCON_STAMP):
	$(PYTHON) -m venv $(COLCON)
	$(COLCON)/bin/python -m pip install -q setuptools colcon-core==0.21.3 colcon-ros==0.5.0 \
		colcon-python-setup-py==0.2.9
	touch $(COLCON_STAMP)

setup: $(STAMP) $(IFACE_STAMP) $(DEVKIT_STAMP) $(COLCON_STAMP)

test: $(STAMP) $(IFACE_STAMP) $(DEVKIT_STAMP) $(COLCON_STAMP)
	$(PY) -m pytest $(PYTEST_ARGS)

demo: $(STAMP) $(IFACE_STAMP)
	$(VENV)/bin/scafusion demo

lint: $(STAMP)
	$(PY) -m pytest -m linter

bench: $(STAMP)
	for b in bench/*.py; do $(PY) $$b || exit 1; done

clean-venv:
	rm -rf $(VENV) $(DEVKIT) $(COLCON) build/interfaces
