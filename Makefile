# Two commands for a newcomer: `make demo` and `make test`. Both install first.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install demo test bench clean

install: $(STAMP)

# pip would byte-compile on one core (35 of its 60 s); compileall does the same on every core (23 s).
$(STAMP): pyproject.toml requirements.lock
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet --no-compile -r requirements.lock
	$(BIN)/python -m compileall -q -j 0 $(VENV)/lib
	$(BIN)/python -m pip install --quiet --no-deps --config-settings editable_mode=compat -e .
	$(BIN)/python -m ipykernel install --user --name lcd_jax --display-name "lcd_jax (.venv)" >/dev/null
	touch $(STAMP)

demo: install
	$(BIN)/lcd demo --workdir runs/demo

test: install
	$(BIN)/python -m pytest -q -n 2 --dist loadfile tests

bench: install
	$(BIN)/lcd bench --json runs/bench.json

clean:
	rm -rf runs .pytest_cache
