"""``jaxattn reproduce capture``: Fig. 3 (success curves) and the Q-table outputs, optionally swept.

Writes into the output folder ``metrics.json``, ``fig3.png`` and the Q-table snapshots
``checkpoints/trial_<t>/`` (one subfolder ``FIELD=VALUE/`` per sweep value, plus ``sweep.png``;
a grid of several swept fields has one subfolder ``F1=V1,F2=V2/`` per point, and ``sweep.png``
is a heatmap per learner, faceted over the third and later fields),
keeps a resumable train state in ``checkpoints/train_state/`` (see jaxattn.files.resume), writes
``config.json`` before compiling and ``summary.json`` (final success ± SE) last.
"""

from __future__ import annotations

import time
from pathlib import Path

from tqdm import tqdm

from jaxattn.app import config as C
from jaxattn.app.runs import (
    as_grid,
    build_capture,
    check_memory,
    grid_points,
    sweep_configs,
    train_capture,
    train_memory,
)
from jaxattn.figures.figure_workers import FigureWorkers, figure_workers, import_in_background
from jaxattn.files import checkpoint as ckpt
from jaxattn.files.background_writes import BackgroundWrites
from jaxattn.files.outputs import format_value, metrics_record, versions, write_json
from jaxattn.files.resume import StateSaver, join_success, prepare_output
from jaxattn.files.summary import summary_rows, write_summary
from jaxattn.trainer import distributed

MOVING_AVERAGE = 2000  # trials, the window of success_std (paper Fig. 3 left)
QTABLES = "jaxattn.experiments.qtables"
FIGURE_MODULES = ("jaxattn.figures.plots", QTABLES, __name__)  # what a figure worker imports first


def fig3(success, names, path: Path, cfg: C.CaptureExperiment, with_n: bool = False) -> Path:
    """``fig3.png`` of one config (the notebook draws its curves with this too); ``with_n``:
    the title names the flip period too (a sweep's folders)."""
    from jaxattn.figures import plots

    return plots.success_curves(
        success,
        names,
        path,
        title=f"σ² = {cfg.task.sigma2:g}" + (f", n = {cfg.task.flip_every}" if with_n else ""),
        labels=plots.learner_labels(cfg.learner.layers),
    )


def _grid_value(v) -> str:
    """A value in a grid point's name: a per-layer tuple of equal entries as one value (as
    ``--sweep`` writes it), other tuples bracketed (their commas are not the fields')."""
    if isinstance(v, tuple | list):
        return format_value(v[0]) if len(set(v)) == 1 else f"[{format_value(v)}]"
    return format_value(v)


def point_name(sweep, w: int) -> str:
    """Grid point ``w``'s name: ``FIELD=VALUE`` for one swept field, ``F1=V1,F2=V2`` for a
    grid; ``""`` without a sweep."""
    grid = as_grid(sweep)
    if not grid:
        return ""
    point = grid_points(grid)[w]
    if len(grid) == 1:
        return f"{grid[0][0]}={format_value(point[0])}"
    return ",".join(f"{name}={_grid_value(v)}" for (name, _), v in zip(grid, point, strict=True))


def sweep_folder(out: Path, sweep, w: int) -> Path:
    """The folder of sweep value (grid point) ``w``: ``out/`` :func:`point_name`."""
    return out / point_name(sweep, w) if sweep else out


def _plain_values(values) -> list:
    return [list(v) if isinstance(v, tuple) else v for v in values]


def identity(cfg: C.CaptureExperiment, sweep) -> dict:
    """What a resumed run must match: the resolved config and the sweep (``[field, values]``
    for one field, ``[[field, values], ...]`` for a grid)."""
    grid = as_grid(sweep)
    if len(grid) == 1:
        saved = [grid[0][0], _plain_values(grid[0][1])]
    else:
        saved = [[name, _plain_values(values)] for name, values in grid] or None
    return {"task": "capture", "config": C.to_dict(cfg), "sweep": saved}


def config_from_identity(ident: dict):
    """Inverse of :func:`identity`: ``(cfg, sweep)``; a grid's sweep is a list of
    ``(field, values)``."""
    cfg = C.from_dict(C.CaptureExperiment, ident["config"])
    saved = ident["sweep"]
    if saved is None:
        return cfg, None

    def values(vs):
        return [tuple(v) if isinstance(v, list) else v for v in vs]

    if isinstance(saved[0], str):
        return cfg, (saved[0], values(saved[1]))
    return cfg, [(name, values(vs)) for name, vs in saved]


def run(
    cfg: C.CaptureExperiment,
    out: Path,
    sweep=None,
    progress: bool = True,
    force: bool = False,
    resume: bool = False,
) -> dict:
    """Train (or continue an interrupted run), then write the files. Returns {folder: metrics}.

    ``sweep``: ``(field, values)``, or a list of them for a grid (their Cartesian product,
    :func:`jaxattn.app.runs.sweep_configs`), all trained in one compiled call."""
    cfg = C.validate(C.resolve(cfg))
    cfgs = [C.validate(c) for c in sweep_configs(cfg, sweep)]
    workers = figure_workers() if distributed.is_primary() else 0  # (checked first)
    out = Path(out)
    ident = identity(cfg, sweep)
    task, layers, _, _, names = build_capture(cfg, sweep)
    # a grid too large for memory is refused before any file is written
    check_memory(train_memory(cfg, len(cfgs), task, layers, len(names), {}), len(cfgs))
    state = prepare_output(out, ident, force=force, resume=resume, total=cfg.run.trials)
    snapshot_trials = set(cfg.checkpoint.trials)
    saver = StateSaver(out, ident, cfg.checkpoint.every, state)

    snap_meta = {
        "kind": "snapshot",
        "task": "capture",
        "versions": versions(),
        "names": list(names),
        "layer_sizes": list(layers.sizes),
        "n_actions": layers.n_actions,
    }

    # The train call's time on snapshots and train states (host copies, handing the writes
    # over); the writes themselves run on a thread (`writes`) while training and the figures go
    # on, and their time is `checkpoint_write_s`.
    spent = {"checkpoint_s": 0.0}

    def on_chunk(p):
        t0 = time.perf_counter()
        bar.update(p.trial - bar.n)
        if p.trial in snapshot_trials:  # persist snapshots as soon as they are taken
            tables = p.tables()  # every process gathers; process 0 alone writes
            for w, c in enumerate(cfgs if distributed.is_primary() else ()):
                writes.submit(
                    ckpt.save,
                    sweep_folder(out, sweep, w) / "checkpoints" / f"trial_{p.trial:09d}",
                    ckpt.snapshot_arrays(tables, names, w),
                    dict(snap_meta, config=C.to_dict(c), trial=p.trial),
                )
        saver.maybe_save(p, final=p.trial == cfg.run.trials, writes=writes)
        spent["checkpoint_s"] += time.perf_counter() - t0

    # What this process imports for its checkpoints (and, without figure workers, its
    # figures), on a thread while XLA compiles.
    later = ("orbax.checkpoint",) + (() if workers else ("jaxattn.figures.plots", QTABLES))
    label = "capture" + _label(sweep) + distributed.label()
    start = state.trial if state else 0
    # Process 0 draws the figures, in worker processes where there are cores to spare (they
    # start now, so that they import while this one compiles and trains).
    with (
        FigureWorkers(workers, FIGURE_MODULES) as figures,
        BackgroundWrites() as writes,
    ):
        with tqdm(
            total=cfg.run.trials, initial=start, desc=label, unit="trial", disable=not progress
        ) as bar:
            result = train_capture(
                cfg,
                sweep,
                on_chunk=on_chunk,
                tables=state.tables if state else None,
                start_trial=start,
                on_compile=lambda: import_in_background(*later),
            )
        # Process 0 writes the files; the others wait for it, and fail if it fails.
        return distributed.on_primary(
            _write, cfg, cfgs, out, sweep, state, result, snapshot_trials, names, layers, spent,
            writes, figures,
        )  # fmt: skip


def _write(
    cfg, cfgs, out, sweep, state, result, snapshot_trials, names, layers, spent, writes, figures
) -> dict:
    """The files of a finished train call: the figures and Q-table outputs drawn by
    ``figures`` (:class:`jaxattn.figures.figure_workers.FigureWorkers`), ``metrics.json`` and the
    summary last, once every figure and every checkpoint of ``writes`` is on disk (a run is
    complete when its summary exists)."""
    start = state.trial if state else 0
    success = join_success(state, result.success)
    records, by_value = {}, {}
    finals = {name: [] for name in result.run_names}
    errors = {name: [] for name in result.run_names}
    for w, c in enumerate(cfgs):
        folder = sweep_folder(out, sweep, w)
        folder.mkdir(parents=True, exist_ok=True)
        figures.submit(
            f"{__name__}:fig3", success[w], result.run_names, folder / "fig3.png", c, bool(sweep)
        )
        snapshots = {}
        for trial in sorted(snapshot_trials):
            if trial in result.snapshots:  # taken in this call: already in memory
                snapshots[trial] = tuple(t[w] for t in result.snapshots[trial])
                continue
            loaded = ckpt.load(  # taken before a resume: read back from its folder
                folder / "checkpoints" / f"trial_{trial:09d}", expect_config=C.to_dict(c)
            )
            snapshots[trial] = ckpt.tables_by_learner(loaded, names)
        for part in ("write_dominance", "write_policy"):
            figures.submit(f"{QTABLES}:{part}", folder, snapshots, names, c, layers)
        # (computed here while the workers draw)
        metrics = metrics_record(
            "capture", C.to_dict(c), c.run.sets, c.run.trials, success[w], result,
            MOVING_AVERAGE, start, backend_requested=cfg.run.backend, **spent,
        )  # fmt: skip
        for name in result.run_names:
            finals[name].append(metrics["final_success"][name])
            errors[name].append(metrics["final_success_se"][name])
        records[folder] = metrics
        by_value[_summary_value(sweep, w)] = metrics
    if sweep:
        sweep_figure(sweep, finals, errors, out / "sweep.png", cfg.run.sets)
    figures.gather()
    writes.wait()
    written = {}
    for folder, metrics in records.items():
        metrics["timing"]["checkpoint_write_s"] = writes.busy_s
        write_json(folder / "metrics.json", metrics, indent=None)  # long per-trial arrays: compact
        written[str(folder)] = metrics
    write_summary(out, "capture", summary_field(sweep), summary_rows(by_value))
    return written


def _label(sweep) -> str:
    grid = as_grid(sweep)
    if len(grid) == 1:
        return f" ({grid[0][0]} x {len(grid[0][1])})"
    if grid:
        return f" ({' x '.join(str(len(v)) for _, v in grid)} grid)"
    return ""


def summary_field(sweep):
    """``summary.json``'s ``field``: the swept field, the list of a grid's fields, or None."""
    grid = as_grid(sweep)
    if len(grid) == 1:
        return grid[0][0]
    return [name for name, _ in grid] or None


def _summary_value(sweep, w: int) -> str:
    """A summary row's ``value``: the swept value (one field), the point's name (a grid)."""
    grid = as_grid(sweep)
    if len(grid) == 1:
        return format_value(grid[0][1][w])
    return point_name(sweep, w)


def sweep_figure(sweep, finals, errors, path: Path, sets: int) -> Path:
    """``sweep.png``: bars over the values of one swept field; for a grid, heatmaps of final
    success over its first two fields, one panel per learner, faceted over the third and later
    fields' values."""
    from jaxattn.figures import plots

    grid = as_grid(sweep)
    title = f"capture task: final success, mean ± SE over {sets} sets"
    if len(grid) == 1:
        return plots.sweep_summary(
            grid[0][0], [format_value(v) for v in grid[0][1]], finals, path, se=errors,
            title=title,
        )  # fmt: skip
    axes = [(name, [_grid_value(v) for v in values]) for name, values in grid]
    learners = {k: v for k, v in finals.items() if not k.startswith("reference")}
    return plots.sweep_grid(axes, learners, path, se=errors, title=title)
