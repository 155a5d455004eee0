# Two commands do everything on a fresh machine with Python 3.11+:
#   make reproduce   - every figure of the paper, into results/
#   make test        - lint, then the test suite (the documentation's -W build among its tests)
#   make test-quick  - the tests a library change most often breaks, in a few minutes
#   make docs        - the documentation site, into build/docs/
#   make notebook    - JupyterLab on notebooks/explore_qtables.ipynb
#   make notebook-run - the same notebook run headless to its end, its figures into results/
#   make browser     - Debian's Chromium, in which the tests open the documentation site
#   make lock        - a new requirements.lock (the newest releases pyproject allows), checked
#
# On a machine with an NVIDIA GPU, add GPU=cuda12 (or cuda13, after the CUDA major version of
# the driver): the same commands then install CUDA-enabled jax at the version pyproject pins,
# e.g. `make reproduce GPU=cuda12`.
comma  := ,
PYTHON ?= python3
GPU    ?=
VENV   := .venv
BIN    := $(VENV)/bin
EXTRAS := dev$(comma)gymnax$(comma)docs$(comma)bench$(if $(GPU),$(comma)$(GPU))
STAMP  := $(VENV)/.installed-$(subst $(comma),-,$(EXTRAS))

.PHONY: venv lock reproduce test test-quick lint docs bench notebook notebook-run browser clean

# pip's --quiet still shows what the build backend warns; setuptools' banner on every editable
# install ("Editable installation ... folders with the same name as your package") is not
# for a user to act on, so it is filtered out; pip's own warnings and errors still show.
EDITABLE := PYTHONWARNINGS='ignore:Editable installation' $(BIN)/python -m pip install --quiet -e

# The environment is locked: requirements.lock holds every package of the dev, gymnax, docs and
# bench extras at the version the documented numbers were made with, with the SHA-256 of each of
# its files; the venv installs exactly those, then the project itself (editable; a GPU extra adds
# jax's CUDA plugins on top). `make lock` refreshes the lock (below).
LOCK := requirements.lock

$(STAMP): pyproject.toml $(LOCK)
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet --require-hashes --no-deps -r $(LOCK)
	$(EDITABLE) '.[$(EXTRAS)]'
	@rm -f $(VENV)/.installed-*
	@touch $(STAMP)

venv: $(STAMP)

# A new lock: the newest release each range of pyproject.toml allows, resolved by uv (for
# Python 3.11 and newer, with the hashes of every file of each release), the venv made from it,
# then the tests that pin what a run computes (the capture golden checksum, the arena's
# fingerprint, the lock itself) and the list of what moved. Commit requirements.lock once the
# numbers the docs state are regenerated with it.
LOCK_ARGS := --extra dev --extra gymnax --extra docs --extra bench --generate-hashes --python-version 3.11 \
             --custom-compile-command 'make lock' --no-annotate
PINNING_TESTS := tests/test_lock.py tests/test_reliability.py::test_golden_checksum \
                 tests/test_guiding_env.py::test_the_arenas_fingerprint_is_pinned
lock: $(STAMP)
	$(BIN)/python -m pip install --quiet uv
	cp $(LOCK) $(VENV)/lock.before
	$(BIN)/uv pip compile pyproject.toml $(LOCK_ARGS) --upgrade --quiet -o $(LOCK)
	$(MAKE) venv
	@$(BIN)/python tests/test_lock.py $(VENV)/lock.before $(LOCK)
	$(BIN)/python -m pytest -q -p no:xdist $(PINNING_TESTS)

# The OpenBLAS kernels the documented numbers were made with (jaxattn.trainer.host pins them
# where the environment names none; these commands pin them also where it names others), on an
# x86-64 CPU with AVX2 and FMA.
BLAS := $(if $(shell grep -qw avx2 /proc/cpuinfo 2>/dev/null && grep -qw fma /proc/cpuinfo && echo y),OPENBLAS_CORETYPE=Haswell)

reproduce: $(STAMP)
	$(BLAS) $(BIN)/jaxattn reproduce all --out results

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
	@$(BLAS) $(BIN)/python -m pytest -q $(if $(filter 0,$(TEST_WORKERS)),,-n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder); \
	rc=$$?; if [ $$rc -eq 5 ]; then echo "pytest collected no tests"; fi; exit $$rc

# The quick tier: the tests a change to the library most often breaks (the learners, the
# capture task, the trainer's numbers, checkpoints, run folders' refusals, validation, the
# lock), without the arena, the site, the notebook and the long end-to-end runs. No lint.
QUICK_TESTS := tests/test_learners.py tests/test_learner_api.py tests/test_capture.py \
               tests/test_dominance.py tests/test_episodic.py tests/test_checkpoint.py \
               tests/test_boundary.py tests/test_limits.py tests/test_reliability.py \
               tests/test_lock.py tests/test_packaging.py
test-quick: $(STAMP)
	@$(BIN)/python -m pytest -q $(if $(filter 0,$(TEST_WORKERS)),,-n $(TEST_WORKERS) --dist loadfile) \
	    $(QUICK_TESTS); rc=$$?; if [ $$rc -eq 5 ]; then echo "pytest collected no tests"; fi; exit $$rc

# Warnings are errors: a broken cross-reference, a docstring that does not render or a page
# left out of the table of contents fails the build (tests/test_docs.py builds the same way).
docs: $(STAMP)
	$(BIN)/sphinx-build -W --keep-going -b html docs build/docs

bench: $(STAMP)
	$(BIN)/jaxattn bench --out results/bench

IS_ROOT := $(filter 0,$(shell id -u))

# The notebook in JupyterLab, from the project's venv with the dev and notebook extras (the
# notebook's paths, results/..., are the repository's wherever its kernel starts); as root (a
# container) JupyterLab needs --allow-root.
NOTEBOOK_STAMP := $(VENV)/.notebook-installed
$(NOTEBOOK_STAMP): $(STAMP)
	$(EDITABLE) '.[dev,notebook]'
	@touch $(NOTEBOOK_STAMP)

notebook: $(NOTEBOOK_STAMP)
	$(BIN)/jupyter lab notebooks/explore_qtables.ipynb \
	    --MappingKernelManager.root_dir=$(CURDIR) $(if $(IS_ROOT),--allow-root)

# The notebook executed headless (nbclient's `jupyter execute`, of the dev extra) with its own
# parameters, the venv's kernel: its figures and files go to results/explore_qtables (its paths
# are the repository's wherever the kernel starts), the explorer shows its first maps, and the
# notebook file is left as it is. A cell that runs longer than 10 minutes fails it.
notebook-run: $(STAMP)
	$(BLAS) JUPYTER_PATH=$(CURDIR)/$(VENV)/share/jupyter JAXATTN_NOTEBOOK_WIDGETS=0 \
	    $(BIN)/jupyter execute --timeout=600 notebooks/explore_qtables.ipynb

# tests/test_site.py opens every page of the site in headless Chromium, Debian's package (as
# root, else through sudo). Without it the test fails in CI and is skipped elsewhere.
SUDO := $(if $(IS_ROOT),,sudo)
browser:
	$(SUDO) apt-get update -qq
	DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -qq chromium

clean:
	rm -rf $(VENV) results build *.egg-info
