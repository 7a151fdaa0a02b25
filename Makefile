# Two entry points for a fresh machine: `make demo` (main job on the embedded sample)
# and `make test` (the whole suite). Both create .venv from the project's own files.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp
# Anny builds its model cache on first use (about a minute); keep it inside the checkout
# unless the caller points elsewhere.
export HOLOCAP_CACHE_DIR ?= $(CURDIR)/.cache

.PHONY: demo test clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/holocap capture --out out/demo

test: $(STAMP)
	$(BIN)/python -m pytest -q

clean:
	rm -rf $(VENV) .cache out
