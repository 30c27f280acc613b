# Quick start: `make run` (harvest demo on the simulated robot) and `make test` (whole suite).
# Both bootstrap .venv by themselves when it is missing or older than pyproject.toml.

PYTHON ?= python3.11
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
SUDO   := $(shell [ "$$(id -u)" = 0 ] || echo sudo)

.PHONY: run test test-quick bench lint clean system-deps browser-deps

$(STAMP): pyproject.toml Makefile
	@$(MAKE) --no-print-directory system-deps
	@if ! $(BIN)/python -c 'import sys; assert sys.version_info[:2] == (3, 11)' 2>/dev/null; then \
		rm -rf $(VENV) && $(PYTHON) -m venv $(VENV); fi
	$(BIN)/python -m pip install --quiet --disable-pip-version-check 'torch==2.13.0' -e '.[dev,ros]'
	@touch $(STAMP)

# Open3D's import needs libusb-1.0 (a Debian package, not a wheel).
system-deps:
	@if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then \
		echo "installing libusb-1.0-0 (needed by Open3D)"; \
		$(SUDO) apt-get update -qq && $(SUDO) apt-get install -y -qq libusb-1.0-0; fi

# The HTML report's test opens it in a real headless browser (Debian's Chromium).
browser-deps:
	@if ! command -v chromium >/dev/null 2>&1; then \
		echo "installing chromium (the HTML report's browser test)"; \
		$(SUDO) apt-get update -qq && $(SUDO) apt-get install -y -qq chromium; fi

run: $(STAMP)
	$(BIN)/harvester run --cultivar murano --seed 1

test: $(STAMP) browser-deps
	$(BIN)/python -m pytest

test-quick: $(STAMP)
	$(BIN)/python -m pytest -m 'not slow' -q

bench: $(STAMP)
	$(BIN)/python benchmarks/run_all.py

lint: $(STAMP)
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis .benchmarks
