# coachlab — make run | make test | make check | make bench
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
HOST ?= 127.0.0.1
PORT ?= 8000
PACKAGES := sims learners teaching storage server web bench

.PHONY: run test check bench install clean

$(BIN)/python:
	$(PY) -m venv $(VENV)

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev,fast,ray,postgres]'
	touch $(STAMP)

install: $(STAMP)

run: $(STAMP)
	$(BIN)/coachlab serve --host $(HOST) --port $(PORT)

check: $(STAMP)
	$(BIN)/ruff check sims learners teaching storage server bench coachlab tests
	$(BIN)/ruff format --check sims learners teaching storage server bench coachlab tests
	@# mypy and grimp walk the file system of the root package, so check a copy laid out as
	@# installed (the folders sims/, learners/ ... become coachlab/sims/, coachlab/learners/ ...).
	@rm -rf build/lint && mkdir -p build/lint/coachlab && cp -r coachlab/. build/lint/coachlab/
	@for d in $(PACKAGES); do cp -r $$d build/lint/coachlab/$$d; done
	cd build/lint && ../../$(BIN)/mypy --config-file ../../pyproject.toml \
		-p coachlab.sims -p coachlab.learners -p coachlab.teaching
	cd build/lint && PYTHONPATH=. ../../$(BIN)/lint-imports --config ../../pyproject.toml

# The suite mostly waits (servers, browsers, PostgreSQL, subprocesses), so it runs on more
# pytest-xdist workers than cores; a test file stays on one worker, which shares its module
# fixtures (servers, clusters, the browser). PYTEST_XDIST= runs it in one process.
PYTEST_XDIST ?= -n 4 --dist loadfile
test: $(STAMP) check
	PYTHONASYNCIODEBUG=1 $(BIN)/python -m pytest $(PYTEST_XDIST) $(PYTEST_ARGS)

# Every benchmark section -> bench/report.json + bench/report.md, then the generated block of
# docs/performance.md (BENCH_ARGS=--quick for a seconds-long smoke run into BENCH_OUT).
bench: $(STAMP)
	$(BIN)/python -m coachlab.bench $(BENCH_ARGS)
	@if [ -z "$(BENCH_ARGS)" ]; then $(BIN)/python -m coachlab.bench.report --render-docs; fi

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache build *.egg-info
