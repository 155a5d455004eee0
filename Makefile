# Two commands do everything on a fresh machine with Python 3.11+:
#   make reproduce   - every figure of the paper, into results/
#   make test        - lint, then the test suite (the documentation's -W build among its tests)
#   make docs        - the documentation site, into build/docs/
#   make notebook    - JupyterLab on notebooks/explore_qtables.ipynb
#   make browser     - Debian's Chromium, in which the tests open the documentation site
#
# On a machine with an NVIDIA GPU, add GPU=cuda12 (or cuda13, after the CUDA major version of
# the driver): the same commands then install CUDA-enabled jax at the version pyproject pins,
# e.g. `make reproduce GPU=cuda12`.
comma  := ,
PYTHON ?= python3
GPU    ?=
VENV   := .venv
BIN    := $(VENV)/bin
EXTRAS := dev$(comma)gymnax$(comma)docs$(if $(GPU),$(comma)$(GPU))
STAMP  := $(VENV)/.installed-$(subst $(comma),-,$(EXTRAS))

.PHONY: venv reproduce test lint docs bench notebook browser clean

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[$(EXTRAS)]'
	@rm -f $(VENV)/.installed-*
	@touch $(STAMP)

venv: $(STAMP)

reproduce: $(STAMP)
	$(BIN)/jaxattn reproduce all --out results

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/lint-imports --no-cache

# pytest exits 5 when it collects no test: that is a failure of the suite here too,
# but it is reported as such instead of a bare exit code. The suite runs on one worker per
# core (pytest-xdist; TEST_WORKERS=0 runs it in this process), a file's tests on one worker so
# that its shared fixtures are computed once: most of its time is single-threaded compiling.
# The files go out in tests/conftest.py's order (longest first), not xdist's (most tests first).
TEST_WORKERS ?= auto
test: lint
	@$(BIN)/python -m pytest -q $(if $(filter 0,$(TEST_WORKERS)),,-n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder); \
	rc=$$?; if [ $$rc -eq 5 ]; then echo "pytest collected no tests"; fi; exit $$rc

# Warnings are errors: a broken cross-reference, a docstring that does not render or a page
# left out of the table of contents fails the build (tests/test_docs.py builds the same way).
docs: $(STAMP)
	$(BIN)/sphinx-build -W --keep-going -b html docs build/docs

bench: $(STAMP)
	$(BIN)/jaxattn bench --out results/bench

IS_ROOT := $(filter 0,$(shell id -u))

# The notebook in JupyterLab, from the project's venv with the dev and notebook extras. Its
# kernel starts in the repository's root, as in the tests, so that its paths (results/...) are
# the README's; as root (a container) JupyterLab needs --allow-root.
NOTEBOOK_STAMP := $(VENV)/.notebook-installed
$(NOTEBOOK_STAMP): $(STAMP)
	$(BIN)/python -m pip install --quiet -e '.[dev,notebook]'
	@touch $(NOTEBOOK_STAMP)

notebook: $(NOTEBOOK_STAMP)
	$(BIN)/jupyter lab notebooks/explore_qtables.ipynb \
	    --MappingKernelManager.root_dir=$(CURDIR) $(if $(IS_ROOT),--allow-root)

# tests/test_site.py opens every page of the site in headless Chromium, Debian's package (as
# root, else through sudo). Without it the test fails in CI and is skipped elsewhere.
SUDO := $(if $(IS_ROOT),,sudo)
browser:
	$(SUDO) apt-get update -qq
	DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -qq chromium

clean:
	rm -rf $(VENV) results build *.egg-info
