"""The run of an experiment that trains one batch: every set x learner x sweep value of a
config in one compiled call, with resume, Q-table snapshots, figures and the summary.

:func:`run` is what ``jaxattn reproduce capture`` does, for any task: an experiment gives it
a config, a sweep and a :class:`Outputs` (what its folders hold besides the common files).
It writes into the output folder ``config.json`` before compiling, the snapshots
``checkpoints/trial_<t>/`` as they are taken, a resumable train state in
``checkpoints/train_state/`` (:mod:`jaxattn.files.resume`), and at the end per folder
``metrics.json`` and the success curves, and at the root ``summary.json`` (last). A sweep has
one subfolder ``FIELD=VALUE/`` per value (a grid of several fields ``F1=V1,F2=V2/`` per point)
and ``sweep.png``.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from jaxattn.app import config as C
from jaxattn.app.runs import (
    Batch,
    as_grid,
    batch_memory,
    check_memory,
    check_static,
    disk_line,
    estimate_disk,
    greedy_success,
    grid_points,
    sweep_configs,
    train_run,
)
from jaxattn.figures.figure_workers import FigureWorkers, figure_workers, import_in_background
from jaxattn.files import checkpoint as ckpt
from jaxattn.files.background_writes import BackgroundWrites
from jaxattn.files.outputs import format_value, metrics_record, versions, write_json
from jaxattn.files.resume import (
    StateSaver,
    join_success,
    prepare_output,
    release_output,
    seal_output,
)
from jaxattn.files.summary import summary_rows, write_summary
from jaxattn.trainer import distributed


@dataclass(frozen=True)
class Outputs:
    """What an experiment's folders hold besides ``metrics.json`` and the snapshots.

    ``curves``: the file name of the success curves; ``window``: their moving average
    (trials; the first panel's and that of ``metrics.json``'s ``success_std``, the second
    panel averaging a tenth of it); ``title(cfg, swept)``: the curves' title (``swept``: the folder
    is one point of a sweep, see :func:`point_title`); ``per_folder``: ``"module:function"``
    names called in a figure worker as ``function(folder, snapshots, names, cfg, layers,
    point)`` (``snapshots``: trial -> tables of that folder; ``point``: its sweep point's name,
    ``""`` without a sweep); ``modules``: what a figure worker imports first; ``layer_names``:
    what each layer sees, for the legend (:func:`jaxattn.figures.labels.learner_labels`)."""

    curves: str = "curves.png"
    window: int = 2000
    title: Callable[[object, bool], str] = lambda cfg, swept: ""
    per_folder: tuple[str, ...] = ()
    modules: tuple[str, ...] = ()
    layer_names: tuple[str, ...] = ()


def point_value(v) -> str:
    """A value in a sweep folder's name: a per-layer tuple of equal entries as one value (as
    ``--sweep`` writes it), other tuples bracketed (their commas are not the fields')."""
    if isinstance(v, tuple | list):
        return format_value(v[0]) if len(set(v)) == 1 else f"[{format_value(v)}]"
    return format_value(v)


def point_name(sweep, w: int) -> str:
    """Sweep value (grid point) ``w``'s name, ``F1=V1,F2=V2`` (``FIELD=VALUE`` for one swept
    field); ``""`` without a sweep."""
    grid = as_grid(sweep)
    point = grid_points(grid)[w]
    return ",".join(f"{name}={point_value(v)}" for (name, _), v in zip(grid, point, strict=True))


def sweep_folder(out: Path, sweep, w: int) -> Path:
    """The folder of sweep value (grid point) ``w``: ``out/`` :func:`point_name`."""
    return out / point_name(sweep, w) if sweep else out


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
        return point_value(grid[0][1][w])
    return point_name(sweep, w)


def _label(name: str, sweep) -> str:
    grid = as_grid(sweep)
    if len(grid) == 1:
        return f"{name} ({grid[0][0]} x {len(grid[0][1])})"
    if grid:
        return f"{name} ({' x '.join(str(len(v)) for _, v in grid)} grid)"
    return name


def curves(success, names, path: Path, title: str, labels: dict, window: int = 2000) -> Path:
    """The success curves of one folder (:func:`jaxattn.figures.plots.success_curves`): moving
    averages of ``window`` trials (the band's) and of a tenth of it."""
    from jaxattn.figures import plots

    windows = (window, max(1, window // 10))
    return plots.success_curves(success, names, path, windows=windows, title=title,
                                labels=labels)  # fmt: skip


@dataclass
class _Run:
    """One call of :func:`run`: what its steps share."""

    exp: object
    cfg: object
    cfgs: list
    out: Path
    sweep: object
    batch: Batch
    outputs: Outputs
    state: object
    spent: dict
    greedy: list | None = None  # per sweep value, metrics.json's "greedy" (run(greedy=N))


def run(exp, cfg, out: Path, build: Callable, outputs: Outputs, *, sweep=None,
        progress: bool = True, force: bool = False, resume: bool = False,
        greedy: int = 0) -> dict:  # fmt: skip
    """Train (or continue an interrupted run of) ``cfg`` x ``sweep`` of the experiment ``exp``
    in one compiled call, then write the files. ``build(cfg, cfgs)`` gives the
    :class:`~jaxattn.app.runs.Batch` of the sweep's configs (``cfgs``, checked with
    ``exp.prepare``); a sweep changes only ``exp.sweepable`` fields. With ``greedy`` > 0 the
    final tables are also played greedily, learning off, on that many fresh trials of each set
    (:func:`jaxattn.trainer.evaluate.evaluate_result`): ``metrics.json``'s ``greedy``. Returns
    {folder: metrics}.
    """
    cfg = exp.prepare(cfg)
    cfgs = [exp.prepare(c) for c in sweep_configs(cfg, sweep)]
    check_static(cfg, cfgs, exp.sweepable)
    workers = figure_workers() if distributed.is_primary() else 0  # (checked first)
    out = Path(out)
    batch = build(cfg, cfgs)
    # a grid too large for memory is refused before any file is written
    r = cfg.run
    check_memory(batch_memory(batch, sets=r.sets, trials=r.trials, chunk=r.chunk,
                              snapshots=len(cfg.checkpoint.trials)), len(cfgs))  # fmt: skip
    ident = exp.identity(cfg, sweep)

    def relies_on(trial):  # a train state at `trial` needs the snapshots taken up to it
        return [
            (sweep_folder(out, sweep, w) / "checkpoints" / f"trial_{t:09d}", C.to_dict(c))
            for t in sorted(set(cfg.checkpoint.trials)) if t <= trial
            for w, c in enumerate(cfgs)
        ]  # fmt: skip

    state = prepare_output(out, ident, force=force, resume=resume, total=r.trials,
                           relies_on=relies_on)  # fmt: skip
    if progress and distributed.is_primary():  # what it will write, before it starts
        snaps = len(cfg.checkpoint.trials)
        disk = estimate_disk(batch, sets=r.sets, trials=r.trials, snapshots=snaps)
        tqdm.write(f"{exp.name}: {disk_line(disk, snaps, out)}", file=sys.stderr)
    job = _Run(exp, cfg, cfgs, out, sweep, batch, outputs, state, {"checkpoint_s": 0.0})
    try:
        return _train_and_write(job, ident, workers, progress, greedy)
    finally:
        release_output(out)


def _train_and_write(job: _Run, ident: dict, workers: int, progress: bool, greedy: int) -> dict:
    """:func:`run` once its folder is held: train, then write the files."""
    exp, cfg, cfgs, out, sweep, batch, outputs, state = (
        job.exp, job.cfg, job.cfgs, job.out, job.sweep, job.batch, job.outputs, job.state
    )  # fmt: skip
    r = cfg.run
    saver = StateSaver(out, ident, cfg.checkpoint.every, state)
    snap_meta = {
        "kind": "snapshot", "task": exp.name, "versions": versions(),
        "names": list(batch.names), "layer_sizes": list(batch.layers.sizes),
        "n_actions": batch.layers.n_actions,
    }  # fmt: skip

    # The train call's time on snapshots and train states (host copies, handing the writes
    # over); the writes themselves run on a thread (`writes`) while training and the figures go
    # on, and their time is `checkpoint_write_s`.
    def on_chunk(p):
        t0 = time.perf_counter()
        bar.update(p.trial - bar.n)
        if p.trial in cfg.checkpoint.trials:  # persist snapshots as soon as they are taken
            tables = p.tables()  # every process gathers; process 0 alone writes
            for w, c in enumerate(cfgs if distributed.is_primary() else ()):
                writes.submit(
                    ckpt.save,
                    sweep_folder(out, sweep, w) / "checkpoints" / f"trial_{p.trial:09d}",
                    ckpt.snapshot_arrays(tables, batch.names, w),
                    dict(snap_meta, config=C.to_dict(c), trial=p.trial),
                )
        saver.maybe_save(p, final=p.trial == r.trials, writes=writes)
        job.spent["checkpoint_s"] += time.perf_counter() - t0

    # What this process imports for its checkpoints (and, without figure workers, its
    # figures), on a thread while XLA compiles.
    later = ("orbax.checkpoint",) + (() if workers else ("jaxattn.figures.plots", *outputs.modules))
    start = state.trial if state else 0
    # Process 0 draws the figures, in worker processes where there are cores to spare (they
    # start now, so that they import while this one compiles and trains).
    modules = ("jaxattn.figures.plots", __name__, *outputs.modules)
    with FigureWorkers(workers, modules) as figures, BackgroundWrites() as writes:
        label = _label(exp.name, sweep) + distributed.label()
        with tqdm(
            total=r.trials, initial=start, desc=label, unit="trial", disable=not progress
        ) as bar:
            result = train_run(
                cfg, batch, on_chunk=on_chunk, tables=state.tables if state else None,
                start_trial=start, on_compile=lambda: import_in_background(*later),
            )  # fmt: skip
        if greedy:
            job.greedy = greedy_success(result, batch, cfg.run.seed, greedy)
        # Process 0 writes the files; the others wait for it, and fail if it fails.
        return distributed.on_primary(_write, job, result, writes, figures)


def _snapshots(job: _Run, result, folder: Path, w: int, c) -> dict:
    """Trial -> the tables of folder ``w``: taken in this call (in memory), or before a
    resume (read back from the folder)."""
    snapshots = {}
    for trial in sorted(set(job.cfg.checkpoint.trials)):
        if trial in result.snapshots:
            snapshots[trial] = tuple(t[w] for t in result.snapshots[trial])
            continue
        loaded = ckpt.load(
            folder / "checkpoints" / f"trial_{trial:09d}", expect_config=C.to_dict(c)
        )
        snapshots[trial] = ckpt.tables_by_learner(loaded, job.batch.names)
    return snapshots


def _write(job: _Run, result, writes, figures) -> dict:
    """The files of a finished train call: the figures and per-folder outputs drawn by
    ``figures`` (:class:`jaxattn.figures.figure_workers.FigureWorkers`), ``metrics.json`` and
    the summary last, once every figure and every checkpoint of ``writes`` is on disk (a run is
    complete when its summary exists)."""
    from jaxattn.figures.labels import learner_labels

    start = job.state.trial if job.state else 0
    success = join_success(job.state, result.success)
    records, by_value = {}, {}
    finals = {name: [] for name in result.run_names}
    errors = {name: [] for name in result.run_names}
    labels = learner_labels(job.batch.layers.n_layers, job.outputs.layer_names)
    for w, c in enumerate(job.cfgs):
        folder = sweep_folder(job.out, job.sweep, w)
        folder.mkdir(parents=True, exist_ok=True)
        point = point_name(job.sweep, w) if job.sweep else ""
        title = point_title(job.outputs.title(c, bool(job.sweep)), point)
        figures.submit(f"{__name__}:curves", success[w], result.run_names,
                       folder / job.outputs.curves, title, labels, job.outputs.window)  # fmt: skip
        snapshots = _snapshots(job, result, folder, w, c)
        for part in job.outputs.per_folder if snapshots else ():  # (they draw the snapshots)
            figures.submit(part, folder, snapshots, job.batch.names, c, job.batch.layers, point)
        # (computed here while the workers draw)
        metrics = metrics_record(
            job.exp.name, C.to_dict(c), c.run.sets, c.run.trials, success[w], result,
            job.outputs.window, start, backend_requested=job.cfg.run.backend, **job.spent,
        )  # fmt: skip
        if job.greedy:
            metrics["greedy"] = job.greedy[w]
        for name in result.run_names:
            finals[name].append(metrics["final_success"][name])
            errors[name].append(metrics["final_success_se"][name])
        records[folder] = metrics
        by_value[_summary_value(job.sweep, w)] = metrics
    if job.sweep:
        sweep_figure(job.exp.name, job.sweep, finals, errors, job.out / "sweep.png",
                     job.cfg.run.sets, labels, job.batch.names)  # fmt: skip
    figures.gather()
    writes.wait()
    written = {}
    for folder, metrics in records.items():
        metrics["timing"]["checkpoint_write_s"] = writes.busy_s
        write_json(folder / "metrics.json", metrics, indent=None)  # long per-trial arrays: compact
        written[str(folder)] = metrics
    write_summary(job.out, job.exp.name, summary_field(job.sweep), summary_rows(by_value))
    seal_output(job.out)
    return written


def point_title(title: str, point: str) -> str:
    """A figure title of one sweep folder: the experiment's title and the point's name
    (``""``: not a sweep's folder)."""
    if not point:
        return title
    return f"{title} ({point})" if title else point


def sweep_figure(name: str, sweep, finals, errors, path: Path, sets: int,
                 labels: dict | None = None, learners=None) -> Path:  # fmt: skip
    """``sweep.png``: bars over the values of one swept field; for a grid, heatmaps of final
    success over its first two fields, one panel per learner, faceted over the third and later
    fields' values."""
    from jaxattn.figures import plots

    grid = as_grid(sweep)
    title = f"{name}: final success, mean ± SE over {sets} sets"
    if len(grid) == 1:
        return plots.sweep_summary(
            grid[0][0], [point_value(v) for v in grid[0][1]], finals, path, se=errors,
            title=title, labels=labels,
        )  # fmt: skip
    axes = [(field, [point_value(v) for v in values]) for field, values in grid]
    learners = (
        [k for k in finals if not k.startswith("reference")] if learners is None else learners
    )
    panels = {k: finals[k] for k in learners}
    return plots.sweep_grid(axes, panels, path, se=errors, title=title, labels=labels)
