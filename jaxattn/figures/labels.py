"""Every figure's colour and legend label of each learner and reference policy, defined once
(no matplotlib here: an experiment names its labels without importing it)."""

from __future__ import annotations

COLORS = {
    "sarsa1": "tab:blue",
    "sarsa2": "tab:orange",
    "sarsa3": "tab:green",
    "proposed": "tab:red",
    "proposed2": "tab:purple",
    "reference1": "tab:gray",
    "reference2": "black",
    "random": "tab:gray",
    "scripted": "black",
}
# Colours of policies COLORS does not name (an experiment's own), in the order they come
EXTRA_COLORS = ("tab:brown", "tab:pink", "tab:olive", "tab:cyan", "gold", "navy", "lime")


def colors_of(names) -> dict[str, str]:
    """A distinct colour for each of ``names``: :data:`COLORS`' own, then the next of
    :data:`EXTRA_COLORS` for each name it does not know (in order), cycling."""
    extra = [n for n in names if n not in COLORS]
    return {n: COLORS.get(n) or EXTRA_COLORS[extra.index(n) % len(EXTRA_COLORS)] for n in names}


# What the capture task's layers see (the labels' default)
CAPTURE_LAYERS = ("Δx, Δy", "Δx, Δy, ẏ", "Δx, Δy, ẏ, ẏ_prev")
REFERENCES = {
    "reference1": "reference 1: follow y(t)",
    "reference2": "reference 2: follow y(t) + u",
    "random": "random policy",
}


def learner_labels(n_layers: int, layer_names=CAPTURE_LAYERS, others=None) -> dict[str, str]:
    """Every figure's legend label of each run: ``sarsaK`` with what its layer sees
    (``layer_names[K - 1]``), ``proposed`` with the K layers it adds, ``proposed2`` with
    layers 1 + 2, and the reference policies (``others`` adds or replaces entries)."""
    labels = {f"sarsa{k + 1}": f"SARSA{k + 1} (layer {k + 1}: {name})"
              for k, name in enumerate(layer_names)}  # fmt: skip
    labels["proposed"] = f"proposed (layers {' + '.join(str(k + 1) for k in range(n_layers))})"
    labels["proposed2"] = "proposed2 (layers 1 + 2)"
    return labels | REFERENCES | (others or {})
