# Two targets are the quick start: `make demo` (stitch the bundled sample) and `make test`.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	$(BIN)/python -m stages.register.blockmatch  # compile the block-matching kernels into numba's cache
	$(BIN)/python -c 'from stages.mosaic import canvas; canvas.warm_up()'  # and the canvas's tile kernel
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/flapstitch stitch recordings/airplane01-120.mjpeg -o out/demo --force

test: $(STAMP)
	$(BIN)/python -m pytest -q --durations=12

bench: $(STAMP)
	$(BIN)/python bench/e2e.py

clean:
	rm -rf out $(VENV)
