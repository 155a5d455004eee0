"""Matplotlib figures. Imported only by the CLI, experiments and notebooks, never by the library.

Every function takes plain arrays / dicts (what ``metrics.json`` holds) and a path, draws with the
non-interactive Agg backend, and returns the path written.
"""

from __future__ import annotations

import functools
import itertools
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.ticker  # noqa: E402
import numpy as np  # noqa: E402

from jaxattn.core.analysis import mean_se, moving_average  # noqa: E402
from jaxattn.figures.labels import colors_of, learner_labels  # noqa: E402

LABELS = learner_labels(2)  # the capture task's, K = 2


def save(fig, path, tight: bool = True) -> Path:
    """Write ``fig`` (atomically) and close it. ``tight`` crops to the drawn content, which
    draws the figure twice; a figure laid out on a fixed grid with its own margins skips it. A
    write that fails (a full disk) leaves no partial file."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    fmt = path.suffix.lstrip(".") or "png"
    try:
        fig.savefig(tmp, dpi=120, bbox_inches="tight" if tight else None, format=fmt)
        tmp.replace(path)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        if err.filename is None and err.errno is not None:  # (the PNG encoder names no file)
            raise OSError(err.errno, err.strerror, str(path)) from None
        raise
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    finally:
        plt.close(fig)
    return path


def _curve_title(w: int, n: int, xlabel: str, spread: str) -> str:
    """A panel's title: what its curves average. A run shorter than the window is averaged from
    its first trial on (the moving average's expanding start), and the title says so."""
    if n < w:
        return (
            f"running mean from {xlabel} 1{spread}\n(the run's {n:,} {xlabel}s are fewer than "
            f"the {w:,}-{xlabel} window)"
        )
    return f"{w:,}-{xlabel} moving average{spread}"


def _curve_ylabel(w: int, n: int, xlabel: str) -> str:
    """A panel's y label: the success rate and what it is the mean of."""
    if n < w:
        return f"success rate\n(running mean from {xlabel} 1)"
    return f"success rate\n(mean over the last {w:,} {xlabel}s)"


def _curve_skip(w: int, n: int) -> int:
    """How many first points of a ``w``-window curve of ``n`` points the y range ignores: the
    expanding start averages few trials (the first is one trial's 0 or 1), so its spike would
    set the range. The first window, at most a tenth of the run."""
    return min(w, n // 10)


def _curve_legend(fig, axes) -> None:
    """One legend for the figure, below the panels, off the curves."""
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(
        handles, labels, loc="outside lower center", ncol=min(len(labels), 3), fontsize=9,
        frameon=False,
    )  # fmt: skip


def _curve_figure(curves, n, windows, title, xlabel, dotted, labels,
                 spread=", mean ± std over sets", hide_in_last=()):  # fmt: skip
    """The figure of Fig. 3 / Fig. 8 (not saved): ``curves(w) -> [(name, mean, band or None)]``
    per moving-average window ``w``; the last panel leaves out ``hide_in_last`` (a zoom).

    A panel's y range is 0 to the highest point of its curves and bands after their first
    :func:`_curve_skip` points, plus a tenth: the first trials' averages of few trials may run off
    its top."""
    fig, axes = plt.subplots(
        1, len(windows), figsize=(6 * len(windows), 4.2), squeeze=False, layout="constrained"
    )
    x = np.arange(1, n + 1)
    seen: list[str] = []  # the runs in order, for their colours (colors_of)
    for p, (ax, w) in enumerate(zip(axes[0], windows, strict=True)):
        top, banded = 0.0, False
        skip = _curve_skip(w, n)
        hidden = hide_in_last if p == len(windows) - 1 else ()
        for name, m, s in curves(w):
            if name in hidden:
                continue
            style = ":" if name in dotted else "-"
            seen += [name] if name not in seen else []
            color = colors_of(seen)[name]
            ax.plot(x, m, style, color=color, lw=1.6, label=(labels or LABELS).get(name, name))
            top = max(top, float(np.max(m[skip:])))
            if s is not None and name not in dotted:
                ax.fill_between(x, m - s, m + s, color=color, alpha=0.15, lw=0)
                top = max(top, float(np.max((m + s)[skip:])))
                banded = True
        ax.set_xlabel(xlabel)
        ax.set_ylabel(_curve_ylabel(w, n, xlabel))
        ax.set_xlim(1, n)
        ax.set_ylim(0, min(1.0, max(0.02, 1.1 * top)))
        ax.grid(alpha=0.3)
        zoom = f"\n(zoomed in: {', '.join(hidden)} not shown)" if hidden else ""
        label = spread if banded else ", mean over sets"
        ax.set_title(_curve_title(w, n, xlabel, label) + zoom, fontsize=11)
    fig.suptitle(f"success rate per {xlabel}" + (f": {title}" if title else ""))
    _curve_legend(fig, axes)
    return fig


def _curve_panels(curves, n, windows, path, title, xlabel, dotted, labels,
                  spread=", mean ± std over sets", hide_in_last=()) -> Path:  # fmt: skip
    """:func:`_curve_figure`, written to ``path``."""
    fig = _curve_figure(curves, n, windows, title, xlabel, dotted, labels, spread, hide_in_last)
    return save(fig, path, tight=False)  # constrained layout keeps the legend in the figure


def success_curves(
    success: np.ndarray,
    names,
    path,
    windows=(2000, 200),
    title: str = "",
    xlabel: str = "trial",
    dotted=("reference1", "reference2", "random"),
    labels: dict[str, str] | None = None,
    band: str = "std",
    hide_in_last: tuple[str, ...] = (),
) -> Path:
    """The paper's Fig. 3 (and Fig. 8): one panel per moving-average window, the mean across
    sets with a band of ± ``band`` ("std": the standard deviation across sets, the paper's;
    "se": the standard error of the mean across sets); references dotted; the legend below the
    panels. The y range fits the curves and their bands after the first window (the spike of
    the first trials' averages of few trials is left out of it); ``hide_in_last`` names runs
    left out of the last panel, which then zooms in on the others. A run shorter than a window
    draws the running mean from its first trial, and its panel's title and y label say so.
    ``success``: [sets, runs, trials] (0/1)."""
    success = np.asarray(success)
    if success.dtype != np.bool_:
        success = success.astype(np.float64)
    n, n_sets = success.shape[-1], success.shape[0]
    if band not in ("std", "se"):
        raise ValueError(f"band must be 'std' or 'se', got {band!r}")

    def curves(w):
        out = []
        for i, name in enumerate(names):  # one run at a time: a tenth of the memory traffic
            ma = moving_average(success[:, i], w)  # [sets, T]; expanding for its first w - 1
            s = ma.std(0)
            if band == "se":
                s = mean_se(ma)[1] if n_sets > 1 else 0 * s
            out.append((name, ma.mean(0), s))
        return out

    spread = f", mean ± {'std' if band == 'std' else 'SE'} over {n_sets} sets"
    return _curve_panels(curves, n, windows, path, title, xlabel, dotted, labels, spread,
                         hide_in_last)  # fmt: skip


# The quantity each sweepable field is, for axis labels (the symbols and units of docs/spec.md).
QUANTITIES = {
    "task.sigma2": "σ² [m²], variance of the agent's step",
    "task.u0": "u₀ [m], the agent's drift",
    "task.robot_radius": "R [m], robot radius",
    "task.move": "Δ [m], robot step",
    "task.flip_every": "n, steps between flips of u",
    "task.random_start_sign": "random sign of u at the start",
    "learner.alpha": "α per layer (learning rate)",
    "learner.lam": "λ per layer (weight)",
    "learner.bias": "b (optimistic bias)",
    "learner.epsilon": "ε (exploration rate)",
    "learner.gamma": "γ (discount)",
}


def sweep_summary(
    field: str,
    values,
    final: dict[str, list[float]],
    path,
    se: dict[str, list[float | None]] | None = None,
    title: str = "",
    labels: dict[str, str] | None = None,
) -> Path:
    """Final success of each learner / reference against the sweep values, ± the standard
    error across sets (``se``, same layout as ``final``) as error bars; ``labels``: the legend's
    name of each (default: the capture task's)."""
    names = labels or LABELS
    colors = colors_of(list(final))
    fig, ax = plt.subplots(figsize=(6.4, 4.4), layout="constrained")
    ticks = [str(v) for v in values]
    n = len(final)
    width = 0.8 / max(n, 1)
    for i, (name, ys) in enumerate(final.items()):
        xs = np.arange(len(values)) + (i - (n - 1) / 2) * width
        err = None
        if se is not None:
            err = [np.nan if e is None else e for e in se[name]]
        ax.bar(xs, ys, width, yerr=err, capsize=3, color=colors[name],
               label=names.get(name, name), error_kw={"lw": 1.2, "ecolor": "0.55"})  # fmt: skip
    ax.set_xticks(np.arange(len(values)), ticks)
    ax.set_xlabel(QUANTITIES.get(field, field))
    ax.set_ylabel("final success (last 10 % of trials)")
    ax.set_title(title or f"final success against {field}, mean ± SE over sets", fontsize=11)
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.15), ncol=3, frameon=False)
    ax.grid(alpha=0.3, axis="y")
    return save(fig, path)


SHORT = {"task.sigma2": "σ²", "task.u0": "u₀", "task.robot_radius": "R", "task.move": "Δ",
         "task.flip_every": "n", "learner.alpha": "α", "learner.lam": "λ", "learner.bias": "b",
         "learner.epsilon": "ε", "learner.gamma": "γ"}  # fmt: skip


def _success_map(ax, v, se, xlabels, ylabels, vmin, vmax, mark=None, paper=None):
    """One heatmap of final success ``v`` [rows, cols], each cell labelled ``mean ± SE``;
    ``mark`` (row, col) is framed in red, ``paper`` (row, col) in dashed white."""
    from matplotlib.patches import Rectangle

    im = ax.imshow(v, cmap="viridis", vmin=vmin, vmax=vmax, aspect="auto")
    small = v.size <= 48
    for i in range(v.shape[0]):
        for j in range(v.shape[1]):
            if np.isnan(v[i, j]):
                continue
            err = "" if se is None or not small or np.isnan(se[i, j]) else f"\n±{se[i, j]:.3f}"
            light = v[i, j] > vmin + 0.6 * (vmax - vmin)
            ax.text(j, i, f"{v[i, j]:.3f}{err}", ha="center", va="center",
                    fontsize=7 if small else 5.5, color="black" if light else "white")  # fmt: skip
    if paper is not None:
        i, j = paper
        ax.add_patch(Rectangle((j - 0.4, i - 0.4), 0.8, 0.8, fill=False, ec="white", lw=1.4,
                               ls="--"))  # fmt: skip
    if mark is not None:
        i, j = mark
        ax.add_patch(Rectangle((j - 0.48, i - 0.48), 0.96, 0.96, fill=False, ec="red", lw=2.2))
    ax.set_xticks(range(len(xlabels)), xlabels, fontsize=8)
    ax.set_yticks(range(len(ylabels)), ylabels, fontsize=8)
    return im


def sweep_grid(axes, final: dict[str, list[float]], path, se=None, title: str = "",
               labels: dict[str, str] | None = None) -> Path:  # fmt: skip
    """Final success over a grid of swept fields: a heatmap per learner (columns) over the
    first two fields (rows: the first, columns: the second); a third and later fields give one
    row of panels per combination of their values (small multiples). ``axes`` is
    ``[(field, value labels)]``, ``final`` (and ``se``) per learner a list over the grid's
    points, the first field outermost; ``labels``: each learner's title (default: the capture
    task's)."""
    titles = labels or LABELS
    shape = [len(labels) for _, labels in axes]
    facets = int(np.prod(shape[2:])) if len(shape) > 2 else 1
    names = list(final)

    def panels(xs):  # [points] -> [facets, rows, cols]; a point's index is first-field-outermost
        full = np.asarray([np.nan if x is None else x for x in xs], np.float64).reshape(shape)
        return np.moveaxis(full, (0, 1), (-2, -1)).reshape(facets, shape[0], shape[1])

    vals = {n: panels(final[n]) for n in names}
    errs = {n: panels(se[n]) if se else None for n in names}
    vmin = float(np.nanmin([np.nanmin(v) for v in vals.values()]))
    vmax = max(vmin + 1e-3, float(np.nanmax([np.nanmax(v) for v in vals.values()])))
    facet_labels = [
        ", ".join(f"{SHORT.get(f, f)} = {v}" for (f, _), v in zip(axes[2:], combo, strict=True))
        for combo in itertools.product(*(labels for _, labels in axes[2:]))
    ] or [""]
    w, h = 1.0 + 0.45 * shape[1], 0.8 + 0.4 * shape[0]
    size = (max(3.2, w) * len(names), max(2.6, h) * facets + 0.8)
    fig, grid = plt.subplots(facets, len(names), figsize=size, layout="constrained", squeeze=False)
    for r in range(facets):
        for c, n in enumerate(names):
            ax = grid[r, c]
            e = None if errs[n] is None else errs[n][r]
            im = _success_map(ax, vals[n][r], e, axes[1][1], axes[0][1], vmin, vmax)
            ax.set_title(titles.get(n, n) + (f"\n{facet_labels[r]}" if facets > 1 else ""),
                         fontsize=9)  # fmt: skip
            ax.set_xlabel(QUANTITIES.get(axes[1][0], axes[1][0]), fontsize=8)
            ax.set_ylabel(QUANTITIES.get(axes[0][0], axes[0][0]), fontsize=8)
    fig.colorbar(im, ax=grid, location="right", shrink=0.8, label="final success")
    fig.suptitle(title or "final success over the grid, mean ± SE over sets", fontsize=10)
    return save(fig, path)


# -- Q-tables: dominance (Fig. 4), greedy policies, table slices -----------------------------

SYMBOLS = {"dx": "Δx", "dy": "Δy", "ydot": "ẏ"}
UNITS = {"dx": "m", "dy": "m", "ydot": "m/s"}
UNTOUCHED = "0.4"  # dark grey, unlike any colour of the maps: cells no set learned anything in


def mesh_extent(mesh) -> tuple[float, float, float, float]:
    """``(x_low, x_high, y_low, y_high)`` of a mesh's first two dimensions, for ``imshow``."""
    return (mesh.low[0], mesh.high[0], mesh.low[1], mesh.high[1])


def extra_labels(mesh) -> list[str]:
    """One label per cell of the dimensions after the first two (row-major), e.g.
    ``"ẏ ∈ [-3, -2) m/s"``; ``[""]`` for a 2-D mesh."""
    labels = [""]
    for d in range(2, mesh.ndim):
        name = mesh.names[d] if mesh.names else f"x{d}"
        w = (mesh.high[d] - mesh.low[d]) / mesh.cells[d]
        here = [
            f"{SYMBOLS.get(name, name)} ∈ [{mesh.low[d] + i * w:g}, {mesh.low[d] + (i + 1) * w:g})"
            f" {UNITS.get(name, '')}".rstrip()
            for i in range(mesh.cells[d])
        ]
        labels = [f"{a}, {b}" if a else b for a in labels for b in here]
    return labels


def _axis_labels(ax, mesh):
    names = mesh.names or ("x0", "x1")
    ax.set_xlabel(f"{SYMBOLS.get(names[0], names[0])} [{UNITS.get(names[0], '')}]")
    ax.set_ylabel(f"{SYMBOLS.get(names[1], names[1])} [{UNITS.get(names[1], '')}]")


def _robot(ax, radius):
    """The robot's centre O (the origin of (Δx, Δy)) and its half circle of radius R."""
    from matplotlib.patches import Wedge

    ax.add_patch(Wedge((0.0, 0.0), radius, 0, 180, fill=False, ec="k", lw=1.2, clip_on=False))
    ax.plot([0.0], [0.0], "k+", ms=8, mew=1.5, clip_on=False)
    ax.annotate("O", (0.0, 0.0), xytext=(4, -10), textcoords="offset points", fontsize=9)


@functools.cache
def _colormap(name: str):
    return plt.get_cmap(name).with_extremes(bad=UNTOUCHED)


def _image(ax, img, mesh, cmap, vmin, vmax):
    cm = _colormap(cmap)
    img = np.ma.masked_invalid(np.asarray(img, np.float64))
    return ax.imshow(
        img,
        origin="lower",
        extent=mesh_extent(mesh),
        cmap=cm,
        vmin=vmin,
        vmax=vmax,
        interpolation="nearest",
        aspect="auto",
    )


PANEL_CHARS = 52  # characters of 10-point text that fit across one 4.6-inch map panel


def _fill(text: str, panels: int) -> str:
    """``text`` wrapped to the width of ``panels`` map panels (each line kept as given where
    it fits)."""
    import textwrap

    width = PANEL_CHARS * panels
    return "\n".join(textwrap.fill(line, width) for line in text.split("\n"))


def _dominance_bar(fig, im, axes, panels: int, label: str, deep: str, shallow: str) -> None:
    """The colour bar of a dominance figure, on top as in the paper: ticks 0, 0.5 and 1, and
    what they mean in its label, wrapped to the figure's width between phrases (short tick
    labels that cannot run into each other, with one panel or several)."""
    bar = fig.colorbar(im, ax=axes, location="top", shrink=0.8, aspect=12 + 20 * min(panels, 2))
    bar.set_ticks([0.0, 0.5, 1.0], labels=["0", "0.5", "1"])
    phrases = [f"0 (red): {deep},", f"1 (blue): {shallow};", "dark grey: untouched"]
    meaning = " ".join(p.replace(" ", "\u00a0") for p in phrases)  # (no break inside one)
    bar.set_label(_fill(f"{label}\n{meaning}", panels), fontsize=9)


def dominance_maps(
    panels,
    mesh,
    path,
    robot_radius: float | None = None,
    title: str = "",
    label: str = "D1, dominance of layer 1 over layer 2",
) -> Path:
    """The paper's Fig. 4: D1 over the (Δx, Δy) mesh, one panel per ``(title, image)``.

    ``image`` is [Δy rows, Δx columns] (``analysis.dominance_map(...).mean``); ``mesh`` the
    layer-1 mesh. Blue: layer 1 dominates (D1 = 1, shallow attention); red: layer 2 dominates
    (D1 = 0, deep attention); dark grey: no set touched the cell. The colour bar is on top, as
    in the paper, and the robot's centre is marked as the origin O, its half circle around it.
    """
    n = len(panels)
    fig, axes = plt.subplots(
        1, n, figsize=(4.6 * n, 5.2), squeeze=False, sharey=True, layout="constrained"
    )
    im = None
    for ax, (name, img) in zip(axes[0], panels, strict=True):
        im = _image(ax, img, mesh, "coolwarm_r", 0.0, 1.0)
        if robot_radius is not None:
            _robot(ax, robot_radius)
            ax.set_ylim(min(mesh.low[1], 0.0) - 0.6 * robot_radius, mesh.high[1])
        ax.set_title(name, fontsize=10)
        _axis_labels(ax, mesh)
    for ax in axes[0][1:]:
        ax.set_ylabel("")
    _dominance_bar(
        fig, im, list(axes[0]), n, label,
        "layer 2 dominates (deep)", "layer 1 dominates (shallow)",
    )  # fmt: skip
    if title:
        fig.suptitle(_fill(title, n))
    return save(fig, path)


def dominance_rows(rows, mesh, path, robot_radius: float | None = None, title: str = "") -> Path:
    """Fig. 4 for K >= 3 layers: one row per ``(label, panels)``, each panel ``(title, image)``
    as in :func:`dominance_maps` (D_k over the (Δx, Δy) mesh). 1 (blue): the shallower layers
    dominate; 0 (red): the deeper layer dominates; dark grey: untouched."""
    nr, nc = len(rows), max(len(p) for _, p in rows)
    fig, axes = plt.subplots(
        nr, nc, figsize=(4.6 * nc, 4.6 * nr + 0.6), squeeze=False, sharey=True,
        layout="constrained",
    )  # fmt: skip
    im = None
    for r, (label, panels) in enumerate(rows):
        for c, (name, img) in enumerate(panels):
            ax = axes[r][c]
            im = _image(ax, img, mesh, "coolwarm_r", 0.0, 1.0)
            if robot_radius is not None:
                _robot(ax, robot_radius)
                ax.set_ylim(min(mesh.low[1], 0.0) - 0.6 * robot_radius, mesh.high[1])
            ax.set_title(f"{label.splitlines()[0]}, {name}", fontsize=10)
            _axis_labels(ax, mesh)
            if c:
                ax.set_ylabel("")
            else:
                ax.set_ylabel(f"{label}\n{ax.get_ylabel()}", fontsize=9)
    _dominance_bar(
        fig, im, axes.ravel().tolist(), nc, "D_k, eq. 7 per layer",
        "the deeper layer dominates", "the shallower layers dominate",
    )  # fmt: skip
    if title:
        fig.suptitle(_fill(title, nc))
    return save(fig, path)


def policy_maps(
    rows,
    mesh,
    path,
    title: str = "",
    value_label: str = "mean greedy move",
    ticks: dict | None = None,
    vmin: float = -1.0,
    vmax: float = 1.0,
    over: str = "mean over sets",
) -> Path:
    """Greedy choice maps: one row per ``(label, images [n_extra, Δy, Δx])``, one column per
    cell of the mesh's dimensions after (Δx, Δy) (e.g. each ẏ cell); ``mesh`` the deepest mesh.

    ``images`` is ``analysis.policy_map(...).mean``; ``ticks`` names colour-bar values (default
    -1: left, 0: stay, +1: right): purple left, white stay, green right; dark grey: no set
    touched the cell. ``over`` says what the colour bar's value is of (``"set 0"`` for one set).
    """
    ticks = {-1.0: "left", 0.0: "stay", 1.0: "right"} if ticks is None else ticks
    cols = extra_labels(mesh)
    nr, nc = len(rows), len(cols)
    # A fixed grid with a colour-bar column, not the constrained layout: with one panel per
    # (row, ydot cell) the layout engine took most of the capture command's figure time.
    height = 2.3 * nr + 0.8
    fig = plt.figure(figsize=(2.1 * nc + 1.6, height))
    grid = fig.add_gridspec(
        nr, nc + 1, width_ratios=[1.0] * nc + [0.08], wspace=0.12, hspace=0.25,
        top=1 - 0.8 / height, bottom=0.45 / height, left=0.08, right=0.95,
    )  # fmt: skip
    axes = np.empty((nr, nc), dtype=object)
    # Not shared axes (every panel has the mesh's extent anyway; sharing made each panel's
    # limits reach every other), and ticks on the outer panels only: making the ticks of every
    # panel was most of the figure's time.
    for r in range(nr):
        for c in range(nc):
            ax = axes[r][c] = fig.add_subplot(grid[r, c])
            if c:
                ax.yaxis.set_major_locator(matplotlib.ticker.NullLocator())
            if r != nr - 1:
                ax.xaxis.set_major_locator(matplotlib.ticker.NullLocator())
    cax = fig.add_subplot(grid[max(0, nr // 2 - 1) : nr // 2 + 1, nc])
    im = None
    for r, (label, imgs) in enumerate(rows):
        imgs = np.asarray(imgs).reshape((nc,) + np.shape(imgs)[-2:])
        for c in range(nc):
            ax = axes[r][c]
            im = _image(ax, imgs[c], mesh, "PRGn", vmin, vmax)
            if r == 0 and cols[c]:
                ax.set_title(cols[c], fontsize=9)
            if c == 0:
                ax.set_ylabel(f"{label}\n{SYMBOLS.get(mesh.names[1], 'y')} [m]", fontsize=9)
            if r == nr - 1:
                ax.set_xlabel(f"{SYMBOLS.get(mesh.names[0], 'x')} [m]", fontsize=9)
            ax.tick_params(labelsize=7)
    bar = fig.colorbar(im, cax=cax)
    bar.set_ticks(list(ticks))
    bar.set_ticklabels(list(ticks.values()))
    bar.set_label(f"{value_label} ({over}; dark grey: untouched)")
    if title:
        fig.suptitle(title, y=1 - 0.2 / height)
    return save(fig, path, tight=False)  # the fixed grid has its margins


def policy_row(
    panels,
    mesh,
    path,
    title: str = "",
    value_label: str = "greedy move",
    ticks: dict | None = None,
    vmin: float = -1.0,
    vmax: float = 1.0,
) -> Path:
    """Greedy choice maps side by side: one panel per ``(title, image [Δy, Δx])`` over the
    (Δx, Δy) mesh ``mesh`` (e.g. each learner at one ẏ cell), one colour bar below them, colours
    as :func:`policy_maps`'."""
    ticks = {-1.0: "left", 0.0: "stay", 1.0: "right"} if ticks is None else ticks
    n = len(panels)
    fig, axes = plt.subplots(
        1, n, figsize=(3.4 * n, 3.9), squeeze=False, sharey=True, layout="constrained"
    )
    im = None
    for ax, (name, img) in zip(axes[0], panels, strict=True):
        im = _image(ax, img, mesh, "PRGn", vmin, vmax)
        ax.set_title(name, fontsize=10)
        _axis_labels(ax, mesh)
        ax.tick_params(labelsize=8)
    for ax in axes[0][1:]:
        ax.set_ylabel("")
    bar = fig.colorbar(im, ax=list(axes[0]), location="bottom", shrink=0.6, aspect=30)
    bar.set_ticks(list(ticks), labels=list(ticks.values()))
    bar.set_label(_fill(f"{value_label}; dark grey: untouched", n), fontsize=9)
    if title:
        fig.suptitle(_fill(title, n), fontsize=11)
    return save(fig, path)


def q_slices(tables, meshes, path, action_names=("left", "stay", "right"), title="") -> Path:
    """Every action's Q-values of one set and learner, layer by layer, as (Δx, Δy) images.

    ``tables``: tuple over layers of [cells_k, A]; ``meshes``: the layers' meshes
    (``Layers.meshes``). Layer 1 is one row; a deeper layer one row per cell of its further
    dimensions (each ẏ cell). One symmetric colour scale per layer (red > 0 > blue).
    """
    from jaxattn.core.analysis import xy_map

    rows = []
    for k, (t, m) in enumerate(zip(tables, meshes, strict=True)):
        imgs = xy_map(np.moveaxis(np.asarray(t, np.float64), -1, 0), m.cells)  # [A, *extra, y, x]
        imgs = imgs.reshape((imgs.shape[0], -1) + imgs.shape[-2:])
        scale = float(np.nanmax(np.abs(imgs))) or 1.0
        for e, lab in enumerate(extra_labels(m)):
            rows.append((f"Q{k + 1}", lab, imgs[:, e], m, scale))
    n_a = len(action_names)
    fig, axes = plt.subplots(
        len(rows),
        n_a,
        figsize=(2.4 * n_a + 1.5, 2.2 * len(rows) + 0.6),
        squeeze=False,
        layout="constrained",
    )
    names = m.names or ("x0", "x1")
    x_label = f"{SYMBOLS.get(names[0], names[0])} [{UNITS.get(names[0], '')}]"
    y_label = f"{SYMBOLS.get(names[1], names[1])} [{UNITS.get(names[1], '')}]"
    for r, (table, extra, imgs, m, scale) in enumerate(rows):
        for a in range(n_a):
            ax = axes[r][a]
            im = _image(ax, imgs[a], m, "RdBu_r", -scale, scale)
            if r == 0:
                ax.set_title(action_names[a], fontsize=10)
            if a == 0:
                head = f"{table}, {extra}" if extra else table
                ax.set_ylabel(f"{head}\n{y_label}", fontsize=8)
            if r == len(rows) - 1:
                ax.set_xlabel(x_label, fontsize=8)
            ax.tick_params(labelsize=7)
        bar = fig.colorbar(im, ax=list(axes[r]), shrink=0.9)
        bar.set_label(f"{table}(s, a)", fontsize=8)
        bar.ax.tick_params(labelsize=7)
    if title:
        fig.suptitle(title)
    return save(fig, path)


def success_curves_from_metrics(
    metrics: dict,
    path,
    windows=(2000, 200),
    std_window: int = 2000,
    title: str = "",
    dotted=("reference1", "reference2", "random"),
    xlabel: str = "trial",
) -> Path:
    """Fig. 3 from ``metrics.json`` alone, drawn as :func:`success_curves` draws it: moving
    averages of the mean-over-sets success rate (the mean of the sets' moving averages), with
    the ± std band where ``metrics`` records it (``success_std``, of the ``std_window``-trial
    moving average; the other panels have no band)."""
    rates = {k: np.asarray(v, np.float64) for k, v in metrics["success_rate"].items()}
    stds = {k: np.asarray(v, np.float64) for k, v in metrics.get("success_std", {}).items()}
    n = len(next(iter(rates.values())))

    def curves(w):
        band = w == std_window or (n < w and n < std_window)  # same clipped window
        return [
            (name, moving_average(rate, w), stds.get(name) if band else None)
            for name, rate in rates.items()
        ]

    return _curve_panels(curves, n, windows, path, title, xlabel, dotted, None)
