# The README's two commands:  `make demo` (the inspector on shipped defaults) and `make test`.
# Both create/refresh .venv themselves; `make test` also installs Debian chromium when missing.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.stamp-install
HOST ?= 127.0.0.1
PORT ?= 8080
API_PORT ?= 8000
# Tests use few threads: 2 cores, torch oversubscription is 10-100x slower.
TEST_ENV := OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 PYTHONHASHSEED=0

.PHONY: venv demo test bench chromium clean

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	# torch first and pinned: 2.13.0 is the CPU build on this machine's disk.
	$(BIN)/python -m pip install -q -c constraints.txt torch
	$(BIN)/python -m pip install -q -c constraints.txt -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

chromium:
	@test -x /usr/bin/chromium || { echo "installing Debian chromium for browser tests"; \
	  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium) >/dev/null \
	  || { echo "could not install chromium (need root + apt)"; exit 1; }; }

demo: venv
	$(BIN)/defwam serve --host $(HOST) --port $(PORT) --api-port $(API_PORT)

test: venv chromium
	$(TEST_ENV) $(BIN)/python -m pytest -q tests

bench: venv
	for b in bench/*.py; do OMP_NUM_THREADS=1 $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) *.egg-info
