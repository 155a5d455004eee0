"""Matplotlib figures. Imported only by the CLI, experiments and notebooks, never by the library.

Every function takes plain arrays / dicts (what ``metrics.json`` holds) and a path, draws with the
non-interactive Agg backend, and returns the path written.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from jaxattn.analysis import moving_average  # noqa: E402

COLORS = {
    "sarsa1": "tab:blue",
    "sarsa2": "tab:orange",
    "proposed": "tab:red",
    "reference1": "tab:gray",
    "reference2": "black",
    "random": "tab:gray",
}
LABELS = {
    "sarsa1": "SARSA1 (layer 1: Δx, Δy)",
    "sarsa2": "SARSA2 (layer 2: Δx, Δy, ẏ)",
    "proposed": "proposed (layers 1 + 2)",
    "reference1": "reference 1: follow y(t)",
    "reference2": "reference 2: follow y(t) + u",
    "random": "random policy",
}


def _save(fig, path) -> Path:
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    fig.savefig(tmp, dpi=120, bbox_inches="tight", format=path.suffix.lstrip(".") or "png")
    plt.close(fig)
    tmp.replace(path)
    return path


def success_curves(
    success: np.ndarray,
    names,
    path,
    windows=(2000, 200),
    title: str = "",
    xlabel: str = "trial",
    dotted=("reference1", "reference2", "random"),
) -> Path:
    """The paper's Fig. 3 (and Fig. 8): one panel per moving-average window, mean ± std across
    sets; references dotted. ``success``: [sets, runs, trials] (0/1)."""
    success = np.asarray(success, np.float64)
    n = success.shape[-1]
    fig, axes = plt.subplots(1, len(windows), figsize=(6 * len(windows), 4.2), squeeze=False)
    x = np.arange(1, n + 1)
    for ax, w in zip(axes[0], windows, strict=True):
        w = min(w, n)
        ma = moving_average(success, w)  # [sets, runs, T]
        for i, name in enumerate(names):
            m, s = ma[:, i].mean(0), ma[:, i].std(0)
            style = ":" if name in dotted else "-"
            color = COLORS.get(name)
            ax.plot(x, m, style, color=color, lw=1.6, label=LABELS.get(name, name))
            if name not in dotted:
                ax.fill_between(x, m - s, m + s, color=color, alpha=0.15, lw=0)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(f"success rate ({w}-{xlabel} moving average)")
        ax.set_xlim(1, n)
        ax.grid(alpha=0.3)
        ax.set_title(f"{title}  {w}-{xlabel} moving average, mean ± std over sets".strip())
    axes[0][0].legend(loc="lower right", fontsize=8)
    return _save(fig, path)


def sweep_summary(field: str, values, final: dict[str, list[float]], path) -> Path:
    """Final success of each learner / reference against the sweep values."""
    fig, ax = plt.subplots(figsize=(6, 4.2))
    labels = [str(v) for v in values]
    n = len(final)
    width = 0.8 / max(n, 1)
    for i, (name, ys) in enumerate(final.items()):
        xs = np.arange(len(values)) + (i - (n - 1) / 2) * width
        ax.bar(xs, ys, width, color=COLORS.get(name), label=LABELS.get(name, name))
    ax.set_xticks(np.arange(len(values)), labels)
    ax.set_xlabel(field)
    ax.set_ylabel("final success (last 10 % of trials)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    return _save(fig, path)
