# promptservo: `make demo` runs the main job, `make test` runs the suite.
# Both set up .venv first when it is missing (torch 2.14.1 / torchvision 0.29.1).
# `make compose-test` builds the Docker stack (deploy/), drives one task through it, tears it down.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.promptservo-installed

.PHONY: setup test demo lint format clean compose-test

setup: $(STAMP)

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.14.1 torchvision==0.29.1
	$(BIN)/pip install -q -e ".[all,dev]"
	@touch $(STAMP)

test: setup browser
	$(BIN)/python -m pytest -q

# Headless Chromium for the dashboard's browser test (tests/test_dashboard.py). Best effort and
# idempotent: installs Debian's chromium + chromium-driver only as root where apt-get exists;
# elsewhere that one test skips and says why.
.PHONY: browser
browser:
	@if command -v chromium >/dev/null 2>&1 && command -v chromedriver >/dev/null 2>&1; then :; \
	elif command -v apt-get >/dev/null 2>&1 && [ "$$(id -u)" = 0 ]; then \
		export DEBIAN_FRONTEND=noninteractive; \
		apt-get install -y -q chromium chromium-driver >/dev/null 2>&1 \
		|| { apt-get update -q >/dev/null 2>&1 \
		     && apt-get install -y -q chromium chromium-driver >/dev/null 2>&1; } \
		|| echo "make browser: could not install chromium; the dashboard browser test will skip"; \
	else \
		echo "make browser: no chromium (apt-get install chromium chromium-driver as root);" \
		     "the dashboard browser test will skip"; \
	fi

demo: setup
	$(BIN)/python -m services.launcher.demo

lint: setup
	$(BIN)/ruff check services tests bench
	$(BIN)/ruff format --check services tests bench

format: setup
	$(BIN)/ruff format services tests bench
	$(BIN)/ruff check --fix services tests bench

clean:
	rm -rf $(VENV) .pytest_cache

compose-test:
	bash deploy/compose-test.sh
