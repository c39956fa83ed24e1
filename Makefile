# The two commands a newcomer needs: `make run` and `make test`. Both create the virtual
# environment on first use (with the `ray` extra: the Ray cluster test). `make test` also installs
# Debian's chromium when it is missing (the viewer test loads the web viewer in a real headless
# browser), Debian's Slurm and munge (the Slurm tests start a private cluster of their own) and
# Debian's kubernetes-client (`kubectl kustomize` renders deploy/kubernetes/); nothing else
# outside this folder.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: run install test lint typecheck pytest browser slurm kubectl netns preview bench clean

$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else "Python >= 3.11 is required (set PYTHON=...)")'
	@$(PYTHON) -c 'import ensurepip' 2>/dev/null || { \
	  echo "installing python3-venv (apt-get): $(PYTHON) -m venv needs it"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && \
	  DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq python3-venv >/dev/null; }
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev,ray]'
	@touch $(STAMP)

## Create the virtual environment and install tfdueling (e.g. on an actor host; no tests run).
install: $(STAMP)

## Start the system: router, replay, learner, 2 actors and the viewer under supervisord
## (Ctrl-C stops it; the live view's address is printed at start).
run: $(STAMP)
	$(BIN)/tfd up

## Render the world preview sheet.
preview: $(STAMP)
	$(BIN)/tfd preview --out runs/preview.png

## Everything CI checks: lint, format, strict typing, the test suite.
test: lint typecheck pytest

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

typecheck: $(STAMP)
	$(BIN)/mypy

pytest: $(STAMP) browser slurm kubectl netns
	$(BIN)/pytest

## A headless browser for the viewer test: Debian's chromium, installed when missing.
browser:
	@command -v chromium >/dev/null || command -v chromium-browser >/dev/null || { \
	  echo "installing chromium (apt-get) for the viewer test"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && \
	  DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq chromium >/dev/null; }

## Slurm's daemons, client and munge for tests/slurm (a private cluster the tests start and stop
## themselves; no system service is started), installed with apt-get when missing.
slurm:
	@{ [ -x /usr/sbin/slurmctld ] && [ -x /usr/sbin/slurmd ] && command -v sbatch >/dev/null && \
	  [ -x /usr/sbin/munged ]; } || { \
	  echo "installing slurmctld, slurmd, slurm-client and munge (apt-get) for the Slurm tests"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && \
	  DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq \
	    slurmctld slurmd slurm-client munge >/dev/null; }

## `ip` for the multi-host tests' network namespaces: Debian's iproute2, installed when missing.
netns:
	@command -v ip >/dev/null || { \
	  echo "installing iproute2 (apt-get) for the multi-host tests' network namespaces"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && \
	  DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq iproute2 >/dev/null; }

## kubectl for the Kubernetes manifests' test: Debian's kubernetes-client, installed when missing.
kubectl:
	@command -v kubectl >/dev/null || { \
	  echo "installing kubernetes-client (apt-get) for the Kubernetes manifests' test"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && \
	  DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq kubernetes-client >/dev/null; }

bench: $(STAMP)
	$(BIN)/tfd bench env

clean:
	rm -rf $(VENV) .mypy_cache .pytest_cache .ruff_cache
