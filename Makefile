# Two entry points for a fresh machine: `make demo` (main job on the embedded sample)
# and `make test` (the whole suite). Both create .venv from the project's own files.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp
# The browser viewer's three.js (and playwright-core for its test), from package-lock.json.
NODE_STAMP := node_modules/.installed-stamp
# Anny builds its model cache on first use (about a minute); keep it inside the checkout
# unless the caller points elsewhere.
export HOLOCAP_CACHE_DIR ?= $(CURDIR)/.cache

.PHONY: demo test clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

$(NODE_STAMP): package.json package-lock.json
	@command -v npm >/dev/null || { echo "npm (Node.js >= 20) is needed for the browser viewer's three.js; install Node.js"; exit 1; }
	npm ci --no-audit --no-fund --loglevel=error
	touch $(NODE_STAMP)

# The sample's four cameras are one phone model (their calibrated focal lengths agree within 0.5%).
demo: $(STAMP) $(NODE_STAMP)
	$(BIN)/holocap capture --out out/demo --same-lens

test: $(STAMP) $(NODE_STAMP)
	$(BIN)/python -m pytest -q

clean:
	rm -rf $(VENV) .cache out node_modules
