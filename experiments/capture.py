"""``jaxattn reproduce capture``: Fig. 3 (success curves) of the paper, optionally swept.

Writes into the output folder ``metrics.json``, ``fig3.png`` and the Q-table snapshots
``checkpoints/trial_<t>/`` (one subfolder ``FIELD=VALUE/`` per sweep value, plus ``sweep.png``).
"""

from __future__ import annotations

from pathlib import Path

from tqdm import tqdm

from experiments.common import format_value, versions, write_json
from jaxattn import checkpoint as ckpt
from jaxattn import config as C
from jaxattn.analysis import success_metrics
from jaxattn.runs import build_capture, sweep_configs, train_capture

MOVING_AVERAGE = 2000  # trials, the window of success_std (paper Fig. 3 left)


def run(
    cfg: C.CaptureExperiment,
    out: Path,
    sweep: tuple[str, list] | None = None,
    progress: bool = True,
) -> dict:
    """Train, then write the files. Returns ``{folder: metrics}``."""
    from jaxattn import plots

    cfg = C.validate(C.resolve(cfg))
    cfgs = [C.validate(c) for c in sweep_configs(cfg, sweep)]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    label = "capture" + (f" ({sweep[0]} x {len(sweep[1])})" if sweep else "")
    _, layers, _, _, names = build_capture(cfg, sweep)
    with tqdm(total=cfg.run.trials, desc=label, unit="trial", disable=not progress) as bar:
        result = train_capture(cfg, sweep, on_chunk=lambda p: bar.update(p.trial - bar.n))
    written = {}
    finals = {name: [] for name in result.run_names}
    for w, c in enumerate(cfgs):
        folder = out / f"{sweep[0]}={format_value(sweep[1][w])}" if sweep else out
        folder.mkdir(parents=True, exist_ok=True)
        metrics = {
            "task": "capture",
            "config": C.to_dict(c),
            "sets": c.run.sets,
            "trials": c.run.trials,
            **success_metrics(result.success[w], result.run_names, MOVING_AVERAGE),
            "timing": {
                "compile_s": result.compile_s,
                "run_s": result.run_s,
                "backend": result.backend,
                "device": result.device,
            },
            "versions": versions(),
        }
        write_json(folder / "metrics.json", metrics)
        meta = {
            "kind": "snapshot",
            "task": "capture",
            "config": metrics["config"],
            "versions": metrics["versions"],
            "names": list(names),
            "layer_sizes": list(layers.sizes),
            "n_actions": layers.n_actions,
        }
        for trial, tables in sorted(result.snapshots.items()):
            ckpt.save(
                folder / "checkpoints" / f"trial_{trial:09d}",
                ckpt.snapshot_arrays(tables, names, w),
                dict(meta, trial=trial),
            )
        plots.success_curves(
            result.success[w],
            result.run_names,
            folder / "fig3.png",
            title=f"σ² = {c.task.sigma2:g}",
        )
        for name in result.run_names:
            finals[name].append(metrics["final_success"][name])
        written[str(folder)] = metrics
    if sweep:
        plots.sweep_summary(
            sweep[0], [format_value(v) for v in sweep[1]], finals, out / "sweep.png"
        )
    return written
