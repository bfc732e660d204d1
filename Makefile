# Flotilla — the two commands are `make demo` and `make test`.
PY      ?= python3.11
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed

SEEDS   ?= 1000

.PHONY: demo test check lint format bench bench-quality chaos mutation clean

$(STAMP): pyproject.toml
	@command -v $(PY) >/dev/null 2>&1 || { echo "need $(PY)"; exit 1; }
	@test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev]'
	@# The Compose file schema, for tests/test_containers.py (docker-compose 1.29 ships it).
	$(BIN)/python -m pip download -q --no-deps -d $(VENV)/cache docker-compose==1.29.2
	@touch $(STAMP)

demo: $(STAMP)
	$(BIN)/flotilla demo

test: $(STAMP)
	$(BIN)/python -m pytest -q

check: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy
	$(BIN)/python -m pytest -q tests/test_purity.py

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

bench: $(STAMP)
	$(BIN)/python -m bench.run
	$(BIN)/python -m bench.throughput --plot bench/out/latency.png
	$(BIN)/python -m bench.scale --robots 5 15 35 100 --runs 2 --topology routers --plot bench/out/scale.png --profile bench/out
	$(BIN)/python -m bench.scale --robots 35 --runs 2 --strategies propose --topology mesh routers --validators 1 4
	$(BIN)/python -m bench.growth --plot bench/out/growth.png

chaos: $(STAMP)
	$(BIN)/python -m flotilla.chaos --seeds $(SEEDS) --processes 2

mutation: $(STAMP)
	$(BIN)/python -m tools.mutation

bench-quality: $(STAMP)
	$(BIN)/python -m bench.quality --scale

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache build *.egg-info mutants
