# promptservo: `make demo` runs the main job, `make test` runs the suite.
# Both set up .venv first when it is missing (torch 2.14.1 / torchvision 0.29.1).
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.promptservo-installed

.PHONY: setup test demo lint format clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.14.1 torchvision==0.29.1
	$(BIN)/pip install -q -e ".[all,dev]"
	@touch $(STAMP)

test: setup
	$(BIN)/python -m pytest -q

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
