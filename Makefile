# One-command set-up, demo and tests. The venv lives at .venv/ and is created when missing.
PYTHON ?= $(shell command -v python3.11 || command -v python3.12 || command -v python3)
VENV := .venv
STAMP := $(VENV)/.installed

.PHONY: setup demo test bench lint clean

setup: $(STAMP)

$(STAMP): requirements.txt requirements-dev.txt setup.py
	bash scripts/setup.sh "$(PYTHON)" "$(VENV)"
	touch $(STAMP)

demo: setup
	$(VENV)/bin/grasp-perception demo --out demo_out

test: setup
	$(VENV)/bin/python -m pytest -q test

lint: setup
	$(VENV)/bin/python -m pytest -q test/test_flake8.py test/test_pep257.py test/test_mypy.py

clean:
	rm -rf $(VENV) demo_out build *.egg-info
