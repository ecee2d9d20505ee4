.PHONY: run test lint bench soak
VENV ?= .venv
run:
	$(VENV)/bin/pongbot serve
test:
	bash .ci/run
lint:
	$(VENV)/bin/ruff check .
bench:
	$(VENV)/bin/pongbot bench all
