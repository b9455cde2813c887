# Quick start: `make demo` (set up and run the whole job on a simulated
# capture) and `make test` (set up and pass the tests). Both create .venv.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip --disable-pip-version-check -q
PKG_DIRS := src engine kernels server client tests

.PHONY: install browser compose demo test lint typecheck unit bench docs-tables clean

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --upgrade pip

# Dependencies, refreshed when pyproject.toml changes.
$(VENV)/.deps: pyproject.toml | $(PY)
	$(PIP) install '.[test,all]'
	touch $@

# The package itself, installed as a wheel (not editable) so that tests and
# mypy see exactly what users get, kernels included.
install: $(VENV)/.deps
	rm -rf build
	$(PIP) install --no-deps --force-reinstall .

# Debian's chromium for the web page's browser test (tests/test_service_page.py),
# installed once when missing; needs root (CI runs as root). Without it the
# browser test skips with the reason (and fails under CI=true).
CHROMIUM ?= /usr/bin/chromium
browser:
	@if [ -x $(CHROMIUM) ]; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
		apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends chromium; \
	else \
		echo "make: $(CHROMIUM) missing and not root: the browser test will skip"; \
	fi

# Debian's docker-compose, which validates docker-compose.yml without a Docker
# engine (tests/test_deployment.py), installed the same way: once, when
# missing, as root. Without it that test skips (and fails under CI=true).
DOCKER_COMPOSE ?= /usr/bin/docker-compose
compose:
	@if [ -x $(DOCKER_COMPOSE) ]; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
		apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends docker-compose; \
	else \
		echo "make: $(DOCKER_COMPOSE) missing and not root: the compose test will skip"; \
	fi

demo: install
	$(VENV)/bin/periscope demo

lint: $(VENV)/.deps
	$(VENV)/bin/ruff check $(PKG_DIRS)
	$(VENV)/bin/ruff format --check $(PKG_DIRS)

typecheck: install
	cd tests && ../$(VENV)/bin/mypy -p periscope

unit: install browser compose
	$(VENV)/bin/pytest -q

test: lint typecheck unit

bench: install
	$(VENV)/bin/periscope bench transport

# docs/accuracy.md and docs/performance.md, re-made from the benchmark JSON kept in
# docs/bench/: accuracy-*.json (runs whose figures are errors and PSNR) and
# performance-*.json (runs on a quiet machine, whose times are the figures).
docs-tables: install
	$(VENV)/bin/periscope bench markdown $(sort $(wildcard docs/bench/accuracy-*.json)) \
		--part accuracy --title Accuracy --out docs/accuracy.md
	$(VENV)/bin/periscope bench markdown $(sort $(wildcard docs/bench/performance-*.json)) \
		--part performance --title Performance --out docs/performance.md

clean:
	rm -rf $(VENV) build *.egg-info periscope-demo
