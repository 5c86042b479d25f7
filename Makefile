VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
LOWEST := .venv-lowest
# The torch version requirements-cpu.txt pins.
TORCH_VERSION := $(shell sed -n 's/^torch==//p' requirements-cpu.txt)
# Where torch comes from: empty for the package registry (on Linux, the CUDA build), or
# https://download.pytorch.org/whl/cpu for the CPU-only build.
TORCH_INDEX ?=

.PHONY: demo test lint bench mutate lowest clean

$(STAMP): pyproject.toml requirements-cpu.txt
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(if $(TORCH_INDEX),$(PY) -m pip install -q torch==$(TORCH_VERSION) --index-url $(TORCH_INDEX))
	$(PY) -m pip install -q -r requirements-cpu.txt
	$(PY) -m pip install -q --no-deps -e .
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/steve-audio demo --out demo_out

test: $(STAMP)
	$(PY) -m pytest

lint: $(STAMP)
	$(VENV)/bin/ruff check . && $(VENV)/bin/ruff format --check .

mutate: $(STAMP)
	$(PY) tests/mutation_check.py
	$(PY) tests/mutmut_modules.py

bench: $(STAMP)
	$(VENV)/bin/steve-audio bench clip

# Every dependency at the lower bound pyproject.toml gives it (uv's lowest-direct resolution),
# torch at its pin, then the suite: the bounds are versions the code is tested with.
lowest: $(STAMP)
	$(PY) -m pip install -q uv
	rm -rf $(LOWEST)
	$(VENV)/bin/uv venv -q --seed --python $(PY) $(LOWEST)
	$(if $(TORCH_INDEX),VIRTUAL_ENV=$(LOWEST) $(VENV)/bin/uv pip install -q \
		"torch==$(TORCH_VERSION)" --index-url $(TORCH_INDEX))
	VIRTUAL_ENV=$(LOWEST) $(VENV)/bin/uv pip install -q --resolution lowest-direct \
		"torch==$(TORCH_VERSION)" -e ".[test,tensorboard]"
	$(LOWEST)/bin/python -m pytest

clean:
	rm -rf $(VENV) $(LOWEST) demo_out
