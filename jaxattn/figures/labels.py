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
