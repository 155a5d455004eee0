"""notebooks/explore_qtables.ipynb runs end to end on a tiny config, both ways (training here
and loading a `reproduce capture` folder), and writes the same numbers the experiment writes."""

import json
import sys
import tempfile
from pathlib import Path

import nbformat
import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK = ROOT / "notebooks" / "explore_qtables.ipynb"
TINY = {"SETS": 2, "TRIALS": 300, "SIGMA2": 0.0225, "SNAPSHOT_TRIALS": (100, 300), "SEED": 0}


def _kernel_manager(tmp_path):
    """A ``python3`` kernel of this interpreter (the venv's), from a private kernel folder, so
    that no globally installed kernel is used."""
    from jupyter_client.kernelspec import KernelSpecManager
    from jupyter_client.manager import KernelManager

    spec = tmp_path / "kernels" / "python3"
    spec.mkdir(parents=True)
    argv = [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"]
    kernel = {"argv": argv, "display_name": "Python 3 (jaxattn venv)", "language": "python"}
    (spec / "kernel.json").write_text(json.dumps(kernel))
    ksm = KernelSpecManager(kernel_dirs=[str(spec.parent)], ensure_native_kernel=False)
    assert ksm.get_kernel_spec("python3").argv[0] == sys.executable
    return KernelManager(kernel_name="python3", kernel_spec_manager=ksm)


def _execute(tmp_path, cwd=ROOT, **params):
    """Run the notebook in ``cwd`` with ``params`` injected after its parameters cell."""
    from nbclient import NotebookClient

    nb = nbformat.read(NOTEBOOK, as_version=4)
    assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code"), "clear outputs"
    at = [i for i, c in enumerate(nb.cells) if "parameters" in c.metadata.get("tags", [])]
    assert len(at) == 1, "the notebook needs exactly one cell tagged 'parameters'"
    source = "\n".join(f"{k} = {v!r}" for k, v in params.items())
    nb.cells.insert(at[0] + 1, nbformat.v4.new_code_cell(source))
    client = NotebookClient(
        nb,
        km=_kernel_manager(tmp_path),
        timeout=240,
        resources={"metadata": {"path": str(cwd)}},
    )
    client.execute()  # raises CellExecutionError if any cell errors
    return nb


def _images(nb) -> int:
    return sum(
        "image/png" in o.get("data", {})
        for c in nb.cells
        if c.cell_type == "code"
        for o in c.outputs
    )


@pytest.mark.timeout(480)
def test_notebook_trains_and_loads_with_the_experiments_numbers(tmp_path):
    from jaxattn import config as C
    from jaxattn.experiments import capture

    cfg = C.CaptureExperiment(
        task=C.CaptureConfig(sigma2=TINY["SIGMA2"]),
        run=C.RunConfig(sets=TINY["SETS"], trials=TINY["TRIALS"], seed=TINY["SEED"]),
        checkpoint=C.CheckpointConfig(trials=TINY["SNAPSHOT_TRIALS"]),
    )
    folder = tmp_path / "capture"
    capture.run(cfg, folder, progress=False)
    want = json.loads((folder / "dominance.json").read_text())
    assert [s["trial"] for s in want["snapshots"]] == [100, 300]
    # a three-layer run (section 6 browses Q3 and D2): trained in the notebook, or loaded
    cfg3 = C.set_field(C.set_field(cfg, "learner.layers", 3), "task.flip_every", 2)
    folder3 = tmp_path / "capture3"
    capture.run(cfg3, folder3, progress=False)
    want3 = json.loads((folder3 / "dominance.json").read_text())
    assert "d2_mean" in want3["snapshots"][-1]

    temp = set(Path(tempfile.gettempdir()).glob("explore_qtables_*"))
    for mode, params in {
        "train": dict(TINY, CHECKPOINT=None, OUT=str(tmp_path / "out_train")),
        "load": {"CHECKPOINT": str(folder), "DEPTH_CHECKPOINT": str(folder3)},  # OUT: default
    }.items():
        cwd = tmp_path / f"cwd_{mode}"
        cwd.mkdir()
        nb = _execute(tmp_path / mode, cwd=cwd, COMPARE_SETS=2, **params)
        out = Path(params.get("OUT", cwd / "results" / "explore_qtables"))
        # curves, Q slices, one set's policy, Fig. 4, all policies, single-set maps; Q3 slices
        # and the three-layer Fig. 4
        assert _images(nb) == 8, mode
        got = json.loads((out / "dominance.json").read_text())
        assert got == want, mode  # same tables -> the experiment's numbers, bit for bit
        got3 = json.loads((out / "depth3" / "dominance.json").read_text())
        assert got3 == want3, mode
        for name in ("fig4.png", "policy.png", "curves.png", "q_slices.png", "fig4_sets.png"):
            assert (out / name).read_bytes()[:4] == b"\x89PNG", (mode, name)
        # the learning curves are fig3.png's, pixel for pixel, trained here or loaded
        assert (out / "curves.png").read_bytes() == (folder / "fig3.png").read_bytes(), mode
    assert set(Path(tempfile.gettempdir()).glob("explore_qtables_*")) == temp  # nothing in /tmp
