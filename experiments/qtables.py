"""Q-table analysis files of one capture config: Fig. 4 (dominance), ``dominance.json`` and the
greedy policy maps.

:func:`write_outputs` is called by ``jaxattn reproduce capture`` for each output folder;
:func:`load_outputs` and :func:`train_small` give the notebook ``notebooks/explore_qtables.ipynb``
the same inputs, read back from a folder's checkpoints or trained on the spot.

``dominance.json``::

    {"learner": "proposed", "sets": S,
     "snapshots": [{"trial": t,
                    "d1_mean": [[...]],  # Δy rows x Δx columns, mean over the touched sets
                    "d1_std": [[...]],   # their standard deviation (ddof 0)
                    "touched_fraction": [[...]],  # fraction of sets that touched the cell
                    "region_means": {"near the robot": m, "sight limit": m, "far": m}},
                   ...],                 # mean of d1_mean over each region's cells (REGIONS)
     "dx_centres": [...], "dy_centres": [...]}   # row i is dy_centres[i], column j dx_centres[j]

``null`` marks a cell no set touched (every value exactly zero: nothing learned there). D1 and
its convention for ties are those of :func:`jaxattn.core.analysis.dominance`.

With three layers (``learner.layers = 3``) each snapshot also holds ``d2_mean``, ``d2_std``,
``d2_touched_fraction`` and ``d2_region_means``: D2 (layers 1-2 against all three, over the
layer-2 cells) on the same (Δy, Δx) grid, pooled over the ẏ cells
(:func:`jaxattn.core.analysis.dominance_map`). A one-layer learner has no dominance: no file.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from jaxattn.core import analysis as A
from jaxattn.files.outputs import write_json
from jaxattn.tasks.capture import LEFT, RIGHT, STAY

DOMINANT = "proposed"  # the learner whose D1 is mapped (the only one with two active layers)

# The places of the paper's reading of Fig. 4 (§III.B.2), as regions of the (Δx, Δy) mesh: the
# cell centres inside each (chosen; the paper draws no borders). "sight limit": the clipped edge
# columns of the Δx mesh, which hold every agent farther than ±0.95 m; "near the robot": within
# 0.3 m of it both ways; "far": the agent still more than 0.6 m above, inside the sight limit.
REGIONS = {
    "near the robot": lambda x, y: (np.abs(x) <= 0.3 + 1e-9) & (y <= 0.3 + 1e-9),
    "sight limit": lambda x, y: np.abs(x) >= 0.95,
    "far": lambda x, y: (np.abs(x) < 0.95) & (y >= 0.6 - 1e-9),
}


def format_regions(means: dict) -> str:
    """``region_means`` as one line: ``near the robot: 0.62, sight limit: 0.71, far: 0.97``."""
    return ", ".join(f"{k}: {'—' if v is None else f'{v:.2f}'}" for k, v in means.items())


def capture_moves(n_actions: int) -> np.ndarray:
    """Each capture action's horizontal move in units of Δ: left -1, stay 0, right +1."""
    moves = np.zeros(n_actions)
    moves[LEFT], moves[STAY], moves[RIGHT] = -1.0, 0.0, 1.0
    return moves


def _json_grid(x: np.ndarray) -> list:
    """A float image as nested lists, NaN -> None (JSON null)."""
    return [[None if np.isnan(v) else float(v) for v in row] for row in np.asarray(x)]


def dominance_record(snapshots: dict[int, tuple], names, cfg, layers) -> dict:
    """The content of ``dominance.json`` (see the module docstring)."""
    mesh1 = layers.meshes[0]
    out = []
    sets = None
    for trial in sorted(snapshots):
        tables = A.learner_tables(snapshots[trial], names, DOMINANT)
        sets = int(tables[0].shape[0])
        m = A.dominance_map(tables, cfg, mesh1.cells)
        snap = {
            "trial": int(trial),
            "d1_mean": _json_grid(m.mean),
            "d1_std": _json_grid(m.std),
            "touched_fraction": _json_grid(m.fraction),
            "region_means": A.region_means(m.mean, mesh1.centres(0), mesh1.centres(1), REGIONS),
        }
        for k in range(2, layers.n_layers):  # D2 (and deeper) with more than two layers
            m = A.dominance_map(tables, cfg, layers.meshes[k - 1].cells, layer=k)
            snap[f"d{k}_mean"] = _json_grid(m.mean)
            snap[f"d{k}_std"] = _json_grid(m.std)
            snap[f"d{k}_touched_fraction"] = _json_grid(m.fraction)
            snap[f"d{k}_region_means"] = A.region_means(
                m.mean, mesh1.centres(0), mesh1.centres(1), REGIONS
            )
        out.append(snap)
    return {
        "learner": DOMINANT,
        "sets": sets,
        "snapshots": out,
        "dx_centres": mesh1.centres(0),
        "dy_centres": mesh1.centres(1),
    }


def learner_presets(cfg, layers) -> dict:
    """Each learner's lam and bias (``learners.presets`` of the config), by name."""
    from jaxattn.app.runs import learner_params

    return learner_params(cfg.learner, layers.n_layers)


def _stage(trial: int, trials: list[int]) -> str:
    if len(trials) > 1 and trial == trials[0]:
        return f"early: trial {trial:,}"
    if trial == trials[-1]:
        return f"final: trial {trial:,}"
    return f"trial {trial:,}"


def write_outputs(
    folder: Path, snapshots: dict[int, tuple], names: tuple[str, ...], cfg, layers
) -> list[Path]:
    """Write ``fig4.png``, ``dominance.json`` and ``policy.png`` of one config into ``folder``
    (:func:`write_dominance`, then :func:`write_policy`).

    Args:
      snapshots: trial -> tuple over layers of float32 [S, L, cells_k, A] (one config's sets;
        ``analysis.snapshots_at(result.snapshots, w)``), L in ``names`` order.
      names: the learners' names (``proposed`` among them).
      cfg: the resolved :class:`jaxattn.app.config.CaptureExperiment` of this folder (lam and bias
        of the total value, the robot's radius, sigma2 for titles).
      layers: the :class:`jaxattn.core.learners.Layers` of the tables.

    fig4.png shows the early (first) and the final (last) snapshot side by side; dominance.json
    holds every snapshot. Returns the paths written.
    """
    return write_dominance(folder, snapshots, names, cfg, layers) + write_policy(
        folder, snapshots, names, cfg, layers
    )


def _checked(folder: Path, snapshots: dict) -> Path:
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    if not snapshots:
        raise ValueError("write_outputs: no snapshot to analyse")
    return folder


def _sigma(cfg) -> str:
    return f"σ² = {cfg.task.sigma2:g}" + (
        f", n = {cfg.task.flip_every}" if cfg.task.flip_every != 1 else ""
    )


def write_dominance(
    folder: Path, snapshots: dict[int, tuple], names: tuple[str, ...], cfg, layers,
    point: str = "",
) -> list[Path]:  # fmt: skip
    """``dominance.json`` and ``fig4.png`` (of two layers or more; none for one layer); the
    arguments as :func:`write_outputs`' (``point``: the sweep point's name, in the title)."""
    from jaxattn.figures import plots

    folder = _checked(folder, snapshots)
    trials = sorted(snapshots)
    paths = []
    sigma = _sigma(cfg) + (f" ({point})" if point else "")
    sets = int(snapshots[trials[0]][0].shape[0])
    if layers.n_layers >= 2:
        record = dominance_record(snapshots, names, cfg, layers)
        paths.append(write_json(folder / "dominance.json", record))
        shown = sorted({trials[0], trials[-1]})
        by_trial = {s["trial"]: s for s in record["snapshots"]}

        def panels(key):
            return [(_stage(t, trials), np.array(by_trial[t][key], np.float64)) for t in shown]

        title = f"Fig. 4: dominance of layer 1 ({DOMINANT}), mean over {sets} sets, {sigma}"
        if layers.n_layers == 2:
            paths.append(
                plots.dominance_maps(
                    panels("d1_mean"),
                    layers.meshes[0],
                    folder / "fig4.png",
                    robot_radius=cfg.task.robot_radius,
                    title=title,
                )
            )
        else:
            rows = [
                ("D1: layer 1 against layers 1-2", panels("d1_mean")),
                ("D2: layers 1-2 against 1-3\n(pooled over the ẏ cells)", panels("d2_mean")),
            ]
            paths.append(
                plots.dominance_rows(
                    rows,
                    layers.meshes[0],
                    folder / "fig4.png",
                    robot_radius=cfg.task.robot_radius,
                    title=f"Fig. 4: dominance ({DOMINANT}), mean over {sets} sets, {sigma}",
                )
            )
    return paths


def write_policy(
    folder: Path, snapshots: dict[int, tuple], names: tuple[str, ...], cfg, layers,
    point: str = "",
) -> list[Path]:  # fmt: skip
    """``policy.png``: each learner's greedy move at every snapshot; the arguments as
    :func:`write_dominance`'."""
    from jaxattn.figures import plots

    folder = _checked(folder, snapshots)
    trials = sorted(snapshots)
    sets = int(snapshots[trials[0]][0].shape[0])
    presets = learner_presets(cfg, layers)
    moves = capture_moves(layers.n_actions)
    # Three layers: the greedy move is averaged over the ẏ_prev cells (36 columns would not
    # read), so policy.png keeps one column per ẏ cell.
    mesh = layers.mesh if layers.mesh.ndim <= 3 else layers.mesh.prefix(3)
    rows = []
    for t in trials:
        for name in names:
            m = A.policy_map(
                A.learner_tables(snapshots[t], names, name),
                presets[name],
                layers.mesh.cells,
                moves,
                pool_after=3,
            )
            rows.append((f"{name}\n{_stage(t, trials)}", m.mean))
    pooled = " over ẏ_prev and" if layers.mesh.ndim > 3 else ""
    return [
        plots.policy_maps(
            rows,
            mesh,
            folder / "policy.png",
            title=f"Greedy policy of each learner (mean{pooled} over {sets} sets), {_sigma(cfg)}"
            + (f" ({point})" if point else ""),
        )
    ]


class Explored(NamedTuple):
    """What the notebook explores: one config's snapshots and success curves.

    snapshots: trial -> tuple over layers of float32 [S, L, cells_k, A].
    names: the learners' names (L axis).
    cfg: the resolved :class:`jaxattn.app.config.CaptureExperiment`.
    layers: the :class:`jaxattn.core.learners.Layers`.
    metrics: ``metrics.json``'s content (success curves), or None if there is none.
    """

    snapshots: dict[int, tuple]
    names: tuple[str, ...]
    cfg: Any
    layers: Any
    metrics: dict | None
    success: Any = None  # bool [sets, runs, trials] when trained here (fig3.png's input)
    folder: Path | None = None  # the output folder it was loaded from


def _layers(cfg):
    from jaxattn.app.runs import capture_task
    from jaxattn.core import learners as L

    task = capture_task(cfg.task, cfg.learner.layers)
    return L.Layers.of(task)


def load_outputs(path) -> Explored:
    """Read the snapshots of one output folder of ``jaxattn reproduce capture``.

    ``path``: the folder holding ``checkpoints/`` (and ``metrics.json``), its ``checkpoints/``
    folder, or one ``checkpoints/trial_<t>/`` checkpoint. Every checkpoint is verified
    (``jaxattn.files.checkpoint.load``) and they must share one config.
    """
    from jaxattn.app import config as C
    from jaxattn.files import checkpoint as ckpt

    path = Path(path)
    if (path / "checkpoints").is_dir():
        path = path / "checkpoints"
    if path.name.startswith("trial_"):
        folders, root = [path], path.parent.parent
    else:
        folders, root = sorted(p for p in path.glob("trial_*") if p.is_dir()), path.parent
    if not folders:
        raise ckpt.CheckpointError(f"{path}: no checkpoints/trial_* folder")
    snaps = ckpt.snapshots_from_checkpoints(ckpt.load(p) for p in folders)
    cfg = C.validate(C.from_dict(C.CaptureExperiment, snaps.config))
    metrics = None
    if (root / "metrics.json").is_file():
        metrics = json.loads((root / "metrics.json").read_text())
    return Explored(snaps.snapshots, snaps.names, cfg, _layers(cfg), metrics, folder=root)


def train_small(
    sets: int = 4,
    trials: int = 2000,
    sigma2: float = 0.0225,
    snapshot_trials: tuple[int, ...] = (),
    seed: int = 0,
    layers: int = 2,
    flip_every: int = 1,
) -> Explored:
    """Train every learner of a small capture config (seconds on a CPU) and return what
    :func:`load_outputs` would read back from its folder. ``snapshot_trials`` () means the
    config's default (early and final); ``layers`` K and ``flip_every`` n as in
    docs/spec.md §2.1."""
    from jaxattn.app import config as C
    from jaxattn.app.runs import train_capture

    cfg = C.CaptureExperiment(
        task=C.CaptureConfig(sigma2=sigma2, flip_every=flip_every),
        learner=C.LearnerConfig(layers=layers),
        run=C.RunConfig(sets=sets, trials=trials, seed=seed),
        checkpoint=C.CheckpointConfig(trials=tuple(snapshot_trials)),
    )
    cfg = C.validate(C.resolve(cfg))
    result = train_capture(cfg)
    names = result.run_names[: result.tables[0].shape[2]]
    metrics = {
        "config": C.to_dict(cfg),
        "sets": sets,
        "trials": trials,
        **A.success_metrics(result.success[0], result.run_names),
    }
    return Explored(
        A.snapshots_at(result.snapshots, 0), names, cfg, _layers(cfg), metrics, result.success[0]
    )


def learning_curves(run: Explored, path) -> Path | None:
    """The learning curves of ``run`` as ``fig3.png`` shows them: drawn as the experiment draws
    them when trained here, that folder's own ``fig3.png`` when loaded, else from
    ``metrics.json`` alone (same layout, a band only where it records one); ``None`` without
    metrics."""
    import shutil

    from jaxattn.figures import plots

    from .capture import fig3

    path = Path(path)
    if run.success is not None:
        return fig3(run.success, run.metrics and list(run.metrics["final_success"]), path, run.cfg)
    if run.folder is not None and (run.folder / "fig3.png").is_file():
        shutil.copyfile(run.folder / "fig3.png", path)
        return path
    if run.metrics is None:
        return None
    return plots.success_curves_from_metrics(
        run.metrics, path, title=f"σ² = {run.cfg.task.sigma2:g}"
    )


# -- the notebook's explorer: controls that redraw the maps of one selection in place ----------

EXPLORER_NOTE = (
    "Explorer (run folder, set, learner, snapshot, ẏ cell): its controls need a Jupyter front "
    "end with ipywidgets; here its first maps, and the static sections below are the report."
)
WIDGETS = "JAXATTN_NOTEBOOK_WIDGETS"  # 1: show the explorer's controls, 0: its static maps


def widget_front_end() -> bool:
    """Whether this kernel's outputs go to a front end that shows widgets: :data:`WIDGETS` if
    it is ``1`` or ``0``, else whether the cell running now was sent by a notebook front end
    (JupyterLab and Notebook 7 send the cell's id with it; nbclient's runners, as nbconvert,
    papermill and ``jupyter execute``, and a plain Python or IPython do not)."""
    import os

    setting = os.environ.get(WIDGETS, "").strip()
    if setting in ("0", "1"):
        return setting == "1"
    try:
        from IPython import get_ipython
    except ImportError:
        return False
    kernel = getattr(get_ipython(), "kernel", None)
    parent = kernel.get_parent() if kernel is not None else None
    return bool((parent or {}).get("metadata", {}).get("cellId"))


def checkout_root() -> Path:
    """The checkout this ``jaxattn`` runs from (the folder of its pyproject.toml), where the
    notebook's relative paths start wherever its kernel was started; the working directory for
    an installed ``jaxattn`` outside a checkout."""
    import jaxattn

    root = Path(jaxattn.__file__).resolve().parents[1]
    return root if (root / "pyproject.toml").is_file() else Path.cwd()


def in_checkout(path) -> Path:
    """``path`` as the notebook reads and writes it: an absolute path as it is, a relative one
    from :func:`checkout_root`."""
    return checkout_root() / Path(path).expanduser()


def ydot_labels(run: Explored) -> list[str]:
    """The labels of the layer-2 mesh's ẏ cells (``"ẏ ∈ [-3, -2) m/s"``), ``[""]`` for a
    one-layer run."""
    from jaxattn.figures import plots

    if run.layers.n_layers < 2:
        return [""]
    return plots.extra_labels(run.layers.meshes[1])


def selection_figures(
    run: Explored, out, set_index: int, learner: str, trial: int, ydot_cell: int
) -> list[Path]:
    """The maps of one selection, written into ``out``: ``explore_q.png`` (``learner``'s Q1 and
    Q2 of set ``set_index`` after ``trial`` trials, Q2 at ẏ cell ``ydot_cell``),
    ``explore_policy.png`` (every learner's greedy move in that set at that ẏ cell) and, with
    two layers or more, ``explore_d1.png`` (D1 of ``proposed`` in that set beside its mean over
    the sets). Raises ValueError for a selection outside the run."""
    from jaxattn.figures import plots

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if trial not in run.snapshots:
        raise ValueError(
            f"snapshot {trial}: the run has snapshots after trials {sorted(run.snapshots)}"
        )
    tables = run.snapshots[trial]
    n_sets = int(tables[0].shape[0])
    if not 0 <= set_index < n_sets:
        raise ValueError(f"set {set_index}: the run has sets 0..{n_sets - 1}")
    labels = ydot_labels(run)
    if not 0 <= ydot_cell < len(labels):
        raise ValueError(f"ẏ cell {ydot_cell}: the run has ẏ cells 0..{len(labels) - 1}")
    meshes = run.layers.meshes
    m1 = meshes[0]
    here = f"set {set_index}, after {trial:,} trials, {_sigma(run.cfg)}"
    at = f" at {labels[ydot_cell]}" if labels[ydot_cell] else ""
    one = [t[set_index] for t in A.learner_tables(tables, run.names, learner)]
    q = [one[0]]
    if len(one) > 1:  # Q2 at one ẏ cell: a table over the layer-1 cells
        q.append(A.mesh_grid(one[1], meshes[1].cells, axis=0)[:, :, ydot_cell].reshape(m1.size, -1))
    paths = [
        plots.q_slices(
            tuple(q), (m1,) * len(q), out / "explore_q.png",
            title=f"{learner}, {here}" + (f"; Q2{at}" if len(q) > 1 else ""),
        )
    ]  # fmt: skip
    presets, moves = learner_presets(run.cfg, run.layers), capture_moves(run.layers.n_actions)
    pool = 3 if run.layers.mesh.ndim > 3 else None  # (ẏ_prev pooled, as in policy.png)
    panels = []
    for name in run.names:
        sel = tuple(t[set_index : set_index + 1] for t in A.learner_tables(tables, run.names, name))
        image = A.policy_map(sel, presets[name], run.layers.mesh.cells, moves, pool_after=pool).mean
        panels.append((name, np.asarray(image).reshape((-1,) + image.shape[-2:])[ydot_cell]))
    paths.append(
        plots.policy_row(
            panels, m1, out / "explore_policy.png", title=f"greedy move{at}, {here}",
            value_label=f"greedy move of set {set_index} (ties: mean of the tied moves)",
        )
    )  # fmt: skip
    if run.layers.n_layers >= 2 and DOMINANT in run.names:
        proposed = A.learner_tables(tables, run.names, DOMINANT)
        d1 = [
            (f"set {set_index}", A.dominance_map(
                tuple(t[set_index : set_index + 1] for t in proposed), run.cfg, m1.cells).mean),
            (f"mean over {n_sets} sets", A.dominance_map(proposed, run.cfg, m1.cells).mean),
        ]  # fmt: skip
        paths.append(
            plots.dominance_maps(
                d1, m1, out / "explore_d1.png", robot_radius=run.cfg.task.robot_radius,
                title=f"D1 of {DOMINANT} after {trial:,} trials, {_sigma(run.cfg)}",
            )
        )  # fmt: skip
    return paths


class Explorer:
    """Controls for a run folder, a set, a learner, a snapshot and a ẏ cell over the maps of
    :func:`selection_figures`, which every change redraws in place (an ``ipywidgets.Output``).

    ``run``: the run shown first, and again when the folder box is emptied; ``folder``: the
    folder it was loaded from (shown in the box), if any; ``out``: the folder of the maps.
    Displayed where no widget front end runs (a rendered page, a headless kernel), it shows
    :data:`EXPLORER_NOTE` as its text. ``paths`` are the maps last drawn, ``error`` the one-line
    reason the last change could not be shown (a folder without checkpoints, say), or ``""``.
    """

    def __init__(self, run: Explored, out, folder: str | None = None):
        import ipywidgets as W

        self.base, self.run, self.out = run, run, Path(out)
        self.paths: list[Path] = []
        self.error = ""
        self._quiet = False
        style = {"description_width": "initial"}
        self.folder = W.Text(
            value=str(folder or ""), description="run folder", continuous_update=False,
            placeholder="an output folder of jaxattn reproduce capture; empty: the run above",
            layout=W.Layout(width="60%"), style=style,
        )  # fmt: skip
        self.set = W.BoundedIntText(description="set", min=0, layout=W.Layout(width="9em"))
        self.learner = W.Dropdown(description="learner", style=style)
        self.snapshot = W.Dropdown(description="snapshot", style=style)
        self.ydot = W.Dropdown(description="ẏ cell", style=style)
        self.status = W.Label()
        self.output = W.Output()
        self._options(run)
        for control in (self.set, self.learner, self.snapshot, self.ydot):
            control.observe(self._changed, names="value")
        self.folder.observe(self._load, names="value")
        self.widget = W.VBox(
            [self.folder, W.HBox([self.set, self.learner, self.snapshot, self.ydot]),
             self.status, self.output]
        )  # fmt: skip
        self.draw()

    def _options(self, run: Explored) -> None:
        """Point the controls at ``run``, keeping each selection it also has."""
        self._quiet = True
        try:
            trials = sorted(run.snapshots)
            self.set.max = int(run.snapshots[trials[0]][0].shape[0]) - 1
            self.set.value = min(self.set.value, self.set.max)
            keep = self.learner.value
            self.learner.options = list(run.names)
            self.learner.value = keep if keep in run.names else run.names[-1]
            if DOMINANT in run.names and keep not in run.names:
                self.learner.value = DOMINANT
            keep = self.snapshot.value
            self.snapshot.options = [(f"trial {t:,}", t) for t in trials]
            self.snapshot.value = keep if keep in trials else trials[-1]
            labels = ydot_labels(run)
            keep = self.ydot.value
            self.ydot.options = [(label or "(no ẏ)", i) for i, label in enumerate(labels)]
            self.ydot.value = keep if keep is not None and keep < len(labels) else len(labels) // 2
        finally:
            self._quiet = False

    def _load(self, change=None) -> None:
        from jaxattn.app.config import ConfigError
        from jaxattn.files.checkpoint import CheckpointError

        folder = self.folder.value.strip()
        try:
            run = load_outputs(in_checkout(folder)) if folder else self.base
        except (CheckpointError, ConfigError, OSError, ValueError) as err:
            self._say(f"{folder}: {err}" if folder not in str(err) else str(err))
            return
        self.run = run
        self._options(run)
        self.draw()

    def _changed(self, change) -> None:
        if not self._quiet:
            self.draw()

    def _say(self, error: str) -> None:
        self.error = error
        self.status.value = error

    def draw(self) -> list[Path]:
        """Redraw the maps of the current selection in place; returns their paths."""
        from IPython.display import Image, display

        try:
            paths = selection_figures(
                self.run, self.out, int(self.set.value), self.learner.value,
                int(self.snapshot.value), int(self.ydot.value),
            )  # fmt: skip
        except ValueError as err:
            self._say(str(err))
            return self.paths
        where = self.folder.value.strip() or "the run above"
        self._say("")
        self.status.value = (
            f"{where}: {len(self.run.names)} learners, snapshots {sorted(self.run.snapshots)}"
        )
        self.paths = paths
        with self.output:
            self.output.clear_output(wait=True)
            for p in paths:
                display(Image(filename=str(p)))
        return paths

    def _repr_mimebundle_(self, **kwargs):
        bundle = self.widget._repr_mimebundle_(**kwargs)
        bundle["text/plain"] = EXPLORER_NOTE
        return bundle


def first_selection(run: Explored) -> tuple[int, str, int, int]:
    """What the explorer shows first: set 0, ``proposed`` (else the last learner), the last
    snapshot and the middle ẏ cell, as ``(set, learner, trial, ẏ cell)``."""
    learner = DOMINANT if DOMINANT in run.names else run.names[-1]
    return 0, learner, max(run.snapshots), len(ydot_labels(run)) // 2


def explorer(run: Explored, out, folder: str | None = None) -> Explorer | None:
    """An :class:`Explorer` of ``run`` drawing into ``out`` where a widget front end shows
    it (:func:`widget_front_end`) and ipywidgets is installed, else ``None``: no widget is made,
    so that a headless client has no widget message to wait on."""
    import importlib.util

    if not widget_front_end() or importlib.util.find_spec("ipywidgets") is None:
        return None
    return Explorer(run, out, folder)


def explorer_maps(run: Explored, out) -> list[Path]:
    """The maps the explorer shows first (:func:`first_selection`), drawn into ``out``: what
    the notebook shows in its place without a widget front end."""
    return selection_figures(run, out, *first_selection(run))
