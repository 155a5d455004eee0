import fcntl
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

# Tests see one CPU device unless a test asks for more in a subprocess.
os.environ.setdefault("JAX_PLATFORMS", "cpu")
sys.path.insert(0, str(Path(__file__).parent))

# The suite's programs (and its CLI subprocesses') compile with XLA CPU's legacy fusion emitters:
# that takes about two thirds of the compile time of the default ones on the guiding arena's
# programs, and compiling is most of the suite's time. The numbers are the same: the guard tests
# run without the flag and compare (test_host's capture golden checksum, test_guiding_env's
# arena fingerprint; test_train's and test_kernel's device-count subprocesses too). The
# command line and the library keep XLA's defaults.
TEST_XLA_FLAG = "--xla_cpu_use_fusion_emitters=false"
if TEST_XLA_FLAG not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {TEST_XLA_FLAG}".strip()

# One persistent compilation cache for the whole session, shared by the xdist workers and the
# CLI subprocesses (they inherit the environment): many tests compile the same programs (the
# same arena step, the same chunk function), and on the 2-core CI machine compiling is most of
# the suite's time. A cached executable is the one XLA compiled, so no number changes.
if "JAXATTN_TEST_CACHE" not in os.environ:
    os.environ["JAXATTN_TEST_CACHE"] = tempfile.mkdtemp(prefix="jaxattn-test-cache-")
    os.environ["JAXATTN_TEST_CACHE_OWNER"] = str(os.getpid())
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.environ["JAXATTN_TEST_CACHE"])


# xdist hands each worker whole modules (`make test`: --dist loadfile --no-loadscope-reorder),
# in the order below: the longest modules first (most of their time is XLA compiling the
# arena's programs), so that the workers finish together instead of one of them starting a long
# module last; the site's browser test last, when the site it opens is built. The rest keep
# their order. No test depends on the order.
LONGEST_FIRST = (
    "test_guiding_study.py", "test_run_folder.py", "test_guiding_env.py", "test_guiding_brax.py",
    "test_kernel.py",
    "test_notebook.py", "test_reliability.py", "test_tuning.py", "test_bench.py",
    "test_distributed.py", "test_docs.py", "test_evaluate.py", "test_front_door.py",
    "test_train.py", "test_depth.py", "test_grid.py",
)  # fmt: skip
LAST = ("test_site.py",)


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    rank.update({name: len(items) + i for i, name in enumerate(LAST)})
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable


def pytest_unconfigure(config):
    if os.environ.get("JAXATTN_TEST_CACHE_OWNER") == str(os.getpid()):
        shutil.rmtree(os.environ["JAXATTN_TEST_CACHE"], ignore_errors=True)


@pytest.fixture(scope="session")
def docs_site() -> Path:
    """The site built as `make docs` builds it (-W: any warning fails), once per test session:
    into the session's cache folder, so that the xdist workers share it (the first builds, under
    a lock; test_docs.py and test_site.py read it)."""
    root = Path(os.environ["JAXATTN_TEST_CACHE"]) / "docs"
    root.mkdir(exist_ok=True)
    out = root / "html"
    with open(root / "lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (root / "built").exists():
            shutil.rmtree(out, ignore_errors=True)
            cmd = [sys.executable, "-m", "sphinx", "-W", "--keep-going", "-E", "-q", "-b", "html"]
            docs = Path(__file__).resolve().parents[1] / "docs"
            env = {**os.environ, "JAX_PLATFORMS": "cpu"}
            run = subprocess.run(
                [*cmd, str(docs), str(out)], capture_output=True, text=True, env=env, timeout=540
            )
            assert run.returncode == 0, run.stderr[-4000:]
            (root / "built").touch()
    return out
