"""notebooks/explore_qtables.ipynb runs headless to its end on a tiny config, both ways
(training here and loading a `reproduce capture` folder), with ipywidgets installed and from
another working directory than the repository's, and writes the same numbers the experiment
writes into the repository's results/; headless, its explorer makes no widget and shows its
first maps, in a front end its controls (which redraw the maps); the committed notebook holds
the outputs of a headless run (the docs render them).

``python tests/test_notebook.py`` executes the notebook with its own parameters and stores its
outputs into it, which is how they are made current (``make notebook-run`` runs it the same way,
its outputs left out)."""

import json
import os
import sys
import tempfile
import time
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


WIDGET_VIEW = "application/vnd.jupyter.widget-view+json"


def _execute(tmp_path, cwd=ROOT, **params):
    """Run the notebook headless in ``cwd`` (its stored outputs cleared first) with ``params``
    injected after its parameters cell; a cell that runs 240 s fails it (a hang)."""
    from nbclient import NotebookClient

    nb = nbformat.read(NOTEBOOK, as_version=4)
    for c in nb.cells:
        if c.cell_type == "code":
            c.outputs, c.execution_count = [], None
    nb.metadata.pop("widgets", None)
    at = [i for i, c in enumerate(nb.cells) if "parameters" in c.metadata.get("tags", [])]
    assert len(at) == 1, "the notebook needs exactly one cell tagged 'parameters'"
    if params:
        source = "\n".join(f"{k} = {v!r}" for k, v in params.items())
        nb.cells.insert(at[0] + 1, nbformat.v4.new_code_cell(source))
    client = NotebookClient(
        nb,
        km=_kernel_manager(tmp_path),
        timeout=240,
        resources={"metadata": {"path": str(cwd)}},
    )
    # the kernel decides by itself that no front end shows widgets (JAXATTN_NOTEBOOK_WIDGETS unset)
    env = {k: v for k, v in os.environ.items() if k != "JAXATTN_NOTEBOOK_WIDGETS"}
    client.execute(env=env)  # raises CellExecutionError if any cell errors
    return nb


def _asked(kc, code: str, metadata: dict) -> str:
    """What ``code`` prints, sent to the kernel as an execute request with ``metadata`` (a
    front end's own fields, which nbclient's requests do not carry)."""
    content = {"code": code, "silent": False, "store_history": False, "user_expressions": {},
               "allow_stdin": False, "stop_on_error": True}  # fmt: skip
    msg = kc.session.msg("execute_request", content, metadata=metadata)
    kc.shell_channel.send(msg)
    printed = []
    while True:
        reply = kc.get_iopub_msg(timeout=120)
        if reply["parent_header"].get("msg_id") != msg["header"]["msg_id"]:
            continue
        kind, body = reply["msg_type"], reply["content"]
        assert kind != "error", body.get("evalue")
        if kind == "stream":
            printed.append(body["text"])
        if kind == "status" and body["execution_state"] == "idle":
            return "".join(printed).strip()


def test_a_kernel_shows_widgets_only_for_a_front_ends_cells(tmp_path):
    """JupyterLab's execute requests carry the cell's id; nbclient's (nbconvert, ``jupyter
    execute``, papermill) do not: the explorer is made for the first only.
    JAXATTN_NOTEBOOK_WIDGETS (1 or 0) decides over both."""
    from jaxattn.experiments import qtables

    km = _kernel_manager(tmp_path)
    km.start_kernel(env={k: v for k, v in os.environ.items() if k != qtables.WIDGETS})
    kc = km.client()
    kc.start_channels()
    try:
        kc.wait_for_ready(timeout=120)
        ask = "from jaxattn.experiments import qtables; print(qtables.widget_front_end())"
        lab = {"cellId": "9a1b", "deletedCells": [], "recordTiming": False}
        assert [_asked(kc, ask, m) for m in ({}, lab)] == ["False", "True"]
        for setting in ("0", "1"):
            _asked(kc, f"import os; os.environ[qtables.WIDGETS] = {setting!r}", {})
            got = [_asked(kc, ask, m) for m in ({}, lab)]
            assert got == [str(setting == "1")] * 2, setting
    finally:
        kc.stop_channels()
        km.shutdown_kernel(now=True)


def _explorer_outputs(nb) -> list:
    (cell,) = [c for c in nb.cells if c.cell_type == "code" and "qtables.explorer(" in c.source]
    return cell.outputs


def _widget_views(nb) -> list:
    return [o for c in nb.cells if c.cell_type == "code" for o in c.outputs
            if WIDGET_VIEW in o.get("data", {})]  # fmt: skip


def _files(folder: Path) -> set:
    return {p.relative_to(folder) for p in folder.rglob("*")}


def _images(nb) -> int:
    return sum(
        "image/png" in o.get("data", {})
        for c in nb.cells
        if c.cell_type == "code"
        for o in c.outputs
    )


@pytest.mark.timeout(480)
def test_notebook_trains_and_loads_with_the_experiments_numbers(tmp_path):
    from jaxattn.app import config as C
    from jaxattn.experiments import capture, qtables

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
    in_notebooks = _files(ROOT / "notebooks")
    started = time.time() - 1  # file times may lag the clock by a little
    # loaded: OUT the default, DEPTH_CHECKPOINT relative to the repository (from notebooks/,
    # the same path names another folder)
    for mode, params in {
        "train": dict(TINY, CHECKPOINT=None, OUT=str(tmp_path / "out_train")),
        "load": {"CHECKPOINT": str(folder), "DEPTH_CHECKPOINT": os.path.relpath(folder3, ROOT)},
    }.items():
        cwd = tmp_path / f"cwd_{mode}" if mode == "train" else ROOT / "notebooks"
        cwd.mkdir(exist_ok=True)
        nb = _execute(tmp_path / mode, cwd=cwd, COMPARE_SETS=2, **params)
        out = Path(params.get("OUT", ROOT / "results" / "explore_qtables"))
        # the explorer's three maps; curves, Q slices, one set's policy, Fig. 4, all policies,
        # single-set maps; Q3 slices and the three-layer Fig. 4
        assert _images(nb) == 11, mode
        got = json.loads((out / "dominance.json").read_text())
        assert got == want, mode  # same tables -> the experiment's numbers, bit for bit
        got3 = json.loads((out / "depth3" / "dominance.json").read_text())
        assert got3 == want3, mode
        for name in ("fig4.png", "policy.png", "curves.png", "q_slices.png", "fig4_sets.png"):
            assert (out / name).read_bytes()[:4] == b"\x89PNG", (mode, name)
        # the explorer made no widget (nothing for a headless client to wait on): its note,
        # then its first maps as images
        assert "widgets" not in nb.metadata and not _widget_views(nb), mode
        note, *maps = _explorer_outputs(nb)
        assert note["output_type"] == "stream" and note["text"] == qtables.EXPLORER_NOTE + "\n"
        assert [m["output_type"] for m in maps] == ["display_data"] * 3, mode
        for name in ("explore_q.png", "explore_policy.png", "explore_d1.png"):
            assert (out / "explore" / name).read_bytes()[:4] == b"\x89PNG", (mode, name)
        if mode == "load":  # the repository's results/, kernel started in notebooks/
            for name in ("dominance.json", "fig4.png", "explore/explore_q.png"):
                assert (out / name).stat().st_mtime >= started, name
            assert _files(ROOT / "notebooks") == in_notebooks
        # the learning curves are fig3.png's, pixel for pixel, trained here or loaded
        assert (out / "curves.png").read_bytes() == (folder / "fig3.png").read_bytes(), mode
    assert set(Path(tempfile.gettempdir()).glob("explore_qtables_*")) == temp  # nothing in /tmp


def test_explorer_controls_redraw_the_maps(tmp_path):
    """Each control of the explorer redraws its maps for the new selection; a folder without
    checkpoints is one line in its status, and the maps stay those of the last run shown."""
    from jaxattn.app import config as C
    from jaxattn.experiments import capture, qtables

    run = qtables.train_small(2, 300, 0.0225, (100, 300), 0)
    ex = qtables.Explorer(run, tmp_path / "maps")
    assert [p.name for p in ex.paths] == ["explore_q.png", "explore_policy.png", "explore_d1.png"]
    assert (ex.learner.value, ex.snapshot.value, ex.set.value, ex.error) == ("proposed", 300, 0, "")
    assert [v for _, v in ex.ydot.options] == list(range(6)) and ex.ydot.value == 3

    def drawn():
        return {p.name: p.read_bytes() for p in ex.paths}

    seen = [drawn()]
    # what a headless run shows in the explorer's place: the same first maps
    assert qtables.first_selection(run) == (0, "proposed", 300, 3)
    first = qtables.explorer_maps(run, tmp_path / "first")
    assert {p.name: p.read_bytes() for p in first} == seen[0]
    for control, value in ((ex.learner, "sarsa1"), (ex.snapshot, 100), (ex.set, 1),
                           (ex.ydot, 0)):  # fmt: skip
        control.value = value
        now = drawn()
        assert now != seen[-1], control.description  # redrawn, for the new selection
        seen.append(now)
    assert ex.paths[0].parent == tmp_path / "maps"
    # the maps are the notebook's functions on the selection
    again = qtables.selection_figures(run, tmp_path / "again", 1, "sarsa1", 100, 0)
    assert {p.name: p.read_bytes() for p in again} == seen[-1]
    with pytest.raises(ValueError, match="set 2: the run has sets 0..1"):
        qtables.selection_figures(run, tmp_path / "x", 2, "sarsa1", 100, 0)
    # another folder: its snapshots and sets; a bad one: one line, nothing changed
    ex.folder.value = str(tmp_path / "nothing")
    assert ex.error == f"{tmp_path / 'nothing'}: no checkpoints/trial_* folder"
    assert drawn() == seen[-1]
    cfg = C.CaptureExperiment(
        run=C.RunConfig(sets=3, trials=200), checkpoint=C.CheckpointConfig(trials=(200,))
    )
    capture.run(cfg, tmp_path / "other", progress=False)
    ex.folder.value = str(tmp_path / "other")
    assert ex.error == "" and [v for _, v in ex.snapshot.options] == [200]
    assert ex.snapshot.value == 200 and ex.set.max == 2 and ex.learner.value == "sarsa1"
    assert ex.status.value.startswith(f"{tmp_path / 'other'}: ")
    ex.folder.value = ""  # back to the run it was given
    assert [v for _, v in ex.snapshot.options] == [100, 300]


def test_the_committed_notebook_holds_outputs_without_widget_views():
    """The docs render the notebook as committed: every code cell has its outputs (no error),
    and no output needs a kernel's widgets (the explorer shows its note and first maps)."""
    nb = nbformat.read(NOTEBOOK, as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert all(c.outputs for c in code if "parameters" not in c.metadata.get("tags", [])), [
        c.source[:40] for c in code if not c.outputs
    ]
    kinds = {o.output_type for c in code for o in c.outputs}
    assert "error" not in kinds
    assert not any(WIDGET_VIEW in o.get("data", {}) for c in code for o in c.outputs)
    assert "widgets" not in nb.metadata
    note, *maps = _explorer_outputs(nb)
    from jaxattn.experiments import qtables

    assert note["text"] == qtables.EXPLORER_NOTE + "\n" and len(maps) == 3
    assert _images(nb) == 11


def store_outputs() -> None:
    """Execute the notebook headless with its own parameters and store its outputs into it."""
    with tempfile.TemporaryDirectory(prefix="jaxattn-notebook-") as tmp:
        nb = _execute(Path(tmp))
    assert not _widget_views(nb) and "widgets" not in nb.metadata
    nbformat.write(nb, NOTEBOOK)


if __name__ == "__main__":
    store_outputs()
