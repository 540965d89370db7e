# Two entry points: `make demo` (set up, run the bundled sample) and `make test` (set up, run the tests).
VENV ?= .venv
PY := $(VENV)/bin/python
SAMPLE ?= sample_data/room_moved_box/video.mp4

.PHONY: setup demo test clean

$(VENV)/.installed: pyproject.toml
	bash tools/install_system_deps.sh
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	touch $@

setup: $(VENV)/.installed

demo: setup
	$(VENV)/bin/dlrecon process $(SAMPLE) -o runs/demo
	$(VENV)/bin/dlrecon status runs/demo

test: setup
	$(PY) -m pytest -q

clean:
	rm -rf runs .pytest_cache
