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
# long soak of the appliance on the simulated rig (default 10 min; PONGBOT_SOAK_S=seconds)
soak:
	PONGBOT_SOAK_S=$${PONGBOT_SOAK_S:-600} $(VENV)/bin/python -m pytest tests/app/test_soak.py -s -q
