# Two commands for users: `make demo` and `make test`. Both set up the venv first.
VENV := .venv
PY := $(VENV)/bin/python
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST

.PHONY: bootstrap demo test test-fast bench lint clean lock

bootstrap:
	@scripts/bootstrap

demo: bootstrap
	$(PY) scripts/demo.py

test: bootstrap
	$(PY) -m pytest

test-fast: bootstrap
	$(PY) -m pytest -m "not slow"

bench: bootstrap
	$(PY) bench/run_bench.py

lint: bootstrap
	$(VENV)/bin/ruff check src tests bench scripts launch

lock: bootstrap
	{ echo "# Full resolved set used by CI (pip freeze); regenerate with \`make lock\` after changing requirements.txt."; \
	  $(PY) -m pip freeze --exclude-editable | grep -v -e '^recon_interfaces==' -e ' @ file:' | sort -f; } > constraints.txt

clean:
	rm -rf $(VENV) build out .pytest_cache
