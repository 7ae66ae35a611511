# The two set-up commands of the README: `make demo` (the main job) and `make test` (the suite).
.PHONY: demo test lint env lock

env:
	scripts/bootstrap.sh

demo: env
	.venv/bin/gnmap demo

test: env
	scripts/test.sh

lint: env
	.venv/bin/ruff check . && .venv/bin/ruff format --check .

# Re-resolve requirements.lock and the Docker locks (docs/dependencies.md); `ARGS=--upgrade` for newest.
lock:
	scripts/lock.sh $(ARGS)
