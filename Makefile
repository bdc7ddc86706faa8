# leafgrow: two commands on a fresh machine.
#   make demo   set up, simulate a season, upload it to a local service and serve it on :8000
#   make test   set up, start PostgreSQL and Redis, run ruff, mypy, import rules and the whole pytest suite
.PHONY: demo test setup setup-test lint typecheck pytest services bench clean

demo: setup
	.venv/bin/leafgrow demo

setup:
	bash scripts/setup.sh run

setup-test:
	bash scripts/setup.sh test

lint: setup-test
	.venv/bin/ruff check service workers tests bench migrations
	.venv/bin/lint-imports

typecheck: setup-test
	.venv/bin/mypy service/core

test: setup-test
	.venv/bin/ruff check service workers tests bench migrations
	.venv/bin/lint-imports
	.venv/bin/mypy service/core
	eval "$$(bash scripts/services.sh)" && .venv/bin/pytest -q $(PYTEST_ARGS)

bench: setup-test
	.venv/bin/python bench/accuracy.py --quick
	.venv/bin/python bench/speed.py --quick

clean:
	rm -rf var .pytest_cache .mypy_cache .ruff_cache
