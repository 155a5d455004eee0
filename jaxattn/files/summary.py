"""Results at a glance: the ``summary.json`` rows of a run and the table every reproduce
command ends with."""

from __future__ import annotations

import sys
from pathlib import Path

from jaxattn.files.outputs import read_json, write_json

SUMMARY = "summary.json"


def summary_rows(metrics_by_value: dict[str, dict], unit: str = "trial") -> list[dict]:
    """One row per sweep value (a grid's point name; ``""`` without a sweep) and run name: its
    final success (mean over sets of the last 10 % of trials), the standard error across sets,
    and the sets."""
    rows = []
    for value, m in metrics_by_value.items():
        for name, mean in m["final_success"].items():
            se = m.get("final_success_se", {}).get(name)
            rows.append({"value": value, "name": name, "final_success": mean, "se": se,
                         "sets": m["sets"], "trials": m["trials"], "unit": unit})  # fmt: skip
    return rows


def write_summary(out: Path, task: str, field: str | None, rows: list[dict]) -> Path:
    """``summary.json`` at the root of ``out``: the rows of :func:`summary_rows`. It is the last
    file a finished run writes (a resume that finds it, with the train state at the last trial,
    knows the run is complete)."""
    return write_json(Path(out) / SUMMARY, {"task": task, "field": field, "rows": rows})


def read_summary(out: Path) -> dict | None:
    """``summary.json`` of ``out``, or None if it is missing or cannot be read."""
    data = read_json(Path(out) / SUMMARY)
    return data if isinstance(data, dict) and isinstance(data.get("rows"), list) else None


def format_summary(rows: list[dict], field: str | list[str] | None = None) -> str:
    """The rows as a small text table: one line per run name, one column per sweep value
    (``field=value``; one column without a sweep), each ``mean ± SE``. A grid of several
    fields (``field`` a list) has one line per grid point (its name) and one column per run."""
    names = list(dict.fromkeys(r["name"] for r in rows))
    values = list(dict.fromkeys(r["value"] for r in rows))
    cell = {(r["value"], r["name"]): r for r in rows}
    grid = isinstance(field, list)

    def fmt(r):
        if r is None:
            return "-"
        se = "" if r["se"] is None else f" ± {r['se']:.3f}"
        return f"{r['final_success']:.3f}{se}"

    if grid:
        table = [["grid point"] + names]
        table += [[v] + [fmt(cell.get((v, n))) for n in names] for v in values]
    else:
        heads = [f"{field}={v}" if field else (v or "final success") for v in values]
        table = [[""] + heads] + [[n] + [fmt(cell.get((v, n))) for v in values] for n in names]
    widths = [max(len(row[c]) for row in table) for c in range(len(table[0]))]
    first = rows[0] if rows else {"sets": 0, "trials": 0, "unit": "trial"}
    lines = [
        f"final success (mean over {first['sets']} sets of the last 10 % of "
        f"{first['trials']} {first.get('unit', 'trial')}s, ± standard error across sets):"
    ]
    for row in table:
        lines.append(
            "  " + "  ".join(x.ljust(w) for x, w in zip(row, widths, strict=True)).rstrip()
        )
    return "\n".join(lines)


def print_summary(rows: list[dict], field: str | None = None, file=None) -> None:
    """Print :func:`format_summary` (the CLI's last words after a reproduce command)."""
    print(format_summary(rows, field), file=file or sys.stdout)
