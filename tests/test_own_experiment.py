"""An experiment of one's own, on a task of one's own, in this file alone: registered, it is a
``jaxattn reproduce`` subcommand with --help, --set, a grid --sweep and --resume, and no file of
the library changes for it (docs/adding-an-experiment.md walks through the same code)."""

import json
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxattn.app import batch, experiment
from jaxattn.app import config as C
from jaxattn.app.cli import main
from jaxattn.app.runs import build_batch
from jaxattn.core.mesh import StateMesh
from jaxattn.files import resume

# -- the task: a walk on 0..6 from 3; actions left, stay, right; a move slips (reverses) with
# probability `slip` (traced, so it can be swept); reaching 6 succeeds (+1), 0 fails (-1).


@dataclass(frozen=True)
class Walk:
    n_actions = 3
    max_steps = 9
    mesh = StateMesh((-0.5, -1.5), (6.5, 1.5), (7, 3))  # position, last move
    layer_dims = (1, 2)  # layer 1: the position; layer 2: and the last move
    references = {"always_right": staticmethod(lambda state, params: jnp.int32(2))}

    def draw_trial(self, key, params):
        return jnp.float32(0.0), jax.random.uniform(key, (self.max_steps,))

    def reset_from_noise(self, noise, params):
        return (jnp.int32(3), jnp.int32(0))

    def step_from_noise(self, state, action, u, params):
        move = jnp.where(u < params["slip"], 1 - action, action - 1)
        x = jnp.clip(state[0] + move, 0, 6)
        won, lost = x == 6, x == 0
        reward = jnp.where(won, 1.0, jnp.where(lost, -1.0, 0.0)).astype(jnp.float32)
        return (x, move), reward, won | lost, won

    def observe(self, state, params):
        return jnp.stack([state[0], state[1]]).astype(jnp.float32)


# -- its config: a task section with its range, and the library's learner, run, checkpoint


@dataclass(frozen=True)
class WalkConfig:
    slip: float = C.bounded(0.3, lo=0, hi=1)


@dataclass(frozen=True)
class WalkExperiment:
    task: WalkConfig = field(default_factory=WalkConfig)
    learner: C.LearnerConfig = field(default_factory=C.LearnerConfig)
    run: C.RunConfig = field(default_factory=lambda: C.RunConfig(sets=3, trials=60, chunk=10))
    checkpoint: C.CheckpointConfig = field(default_factory=lambda: C.CheckpointConfig(every=20))


def prepare(cfg: WalkExperiment) -> WalkExperiment:
    cfg = C.resolve(cfg)
    C.check_fields(cfg.task, "task")
    C.validate_learner(cfg.learner, allowed_layers=(2,))
    C.check_fields(cfg.run, "run")
    return cfg


def build(cfg, cfgs):
    return build_batch(Walk(), cfgs, lambda c: {"slip": np.float32(c.task.slip)})


def run(cfg, out, sweep=None, progress=True, force=False, resume=False):
    return batch.run(WALK, cfg, out, build, batch.Outputs(window=10), sweep=sweep,
                     progress=progress, force=force, resume=resume)  # fmt: skip


WALK = experiment.Experiment(
    name="walk",
    summary="the competitive learner on a slippery walk",
    description="Train sarsa1, sarsa2 and proposed on a walk whose moves slip.",
    config=WalkExperiment,
    prepare=prepare,
    run=run,
    sweepable=frozenset({"task.slip", "learner.epsilon", "learner.alpha"}),
    resumable=True,
    examples=("jaxattn reproduce walk --sweep task.slip=0.1,0.3 --out results/walk",),
)


@pytest.fixture(autouse=True)
def registered():
    experiment.register(WALK)
    yield
    experiment.unregister("walk")


def _metrics(folder):
    m = json.loads((folder / "metrics.json").read_text())
    m.pop("timing")
    return m


def test_help_lists_it_with_its_examples(capsys):
    with pytest.raises(SystemExit):
        main(["reproduce", "--help"])
    assert "walk" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["reproduce", "walk", "--help"])
    text = capsys.readouterr().out
    assert "jaxattn reproduce walk --sweep task.slip=0.1,0.3" in text
    assert "task.slip" in text and "--resume" in text and "(default 60)" in text
    assert main(["reproduce", "wakl"]) == 2
    assert "did you mean walk?" in capsys.readouterr().err


def test_set_sweep_and_a_resume_to_the_same_numbers(tmp_path, capsys, monkeypatch):
    argv = ["reproduce", "walk", "--no-progress", "--set", "learner.bias=0.01",
            "--sweep", "task.slip=0.1,0.3", "--sweep", "learner.epsilon=0.05,0.2"]  # fmt: skip
    assert main(argv + ["--out", str(tmp_path / "whole")]) == 0
    points = [f"task.slip={s},learner.epsilon={e}" for s in (0.1, 0.3) for e in (0.05, 0.2)]
    for point in points:
        m = _metrics(tmp_path / "whole" / point)
        assert m["config"]["learner"]["bias"] == 0.01 and m["trials"] == 60
        assert set(m["final_success"]) == {"sarsa1", "sarsa2", "proposed", "always_right"}
    assert "grid point" in capsys.readouterr().out  # the summary table of a grid
    # the same run, interrupted after its first train state, then resumed
    save = resume.StateSaver.maybe_save

    def interrupted(self, progress, final=False, writes=None):
        saved = save(self, progress, final, writes)
        if saved and progress.trial < 60:
            writes and writes.wait()
            raise KeyboardInterrupt
        return saved

    monkeypatch.setattr(resume.StateSaver, "maybe_save", interrupted)
    out = tmp_path / "interrupted"
    assert main(argv + ["--out", str(out)]) == 130
    assert not (out / "summary.json").exists()
    monkeypatch.setattr(resume.StateSaver, "maybe_save", save)
    assert main(["reproduce", "walk", "--no-progress", "--resume", str(out)]) == 0
    for point in points:
        assert _metrics(out / point) == _metrics(tmp_path / "whole" / point), point
    # a field outside the sweepable ones, and a folder of another experiment
    assert main(["reproduce", "walk", "--sweep", "learner.gamma=0.9,1"]) == 2
    assert "not sweepable" in capsys.readouterr().err
    assert main(["reproduce", "capture", "--resume", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"made by jaxattn reproduce walk, not capture; resume it with: jaxattn reproduce " \
           f"walk --resume {out}" in err and err.count("\n") == 1  # fmt: skip


def test_the_docs_page_shows_this_code():
    """docs/adding-an-experiment.md walks through the experiment of this file, line for line."""
    from pathlib import Path

    page = (Path(__file__).parents[1] / "docs" / "adding-an-experiment.md").read_text()
    block = page.split("```python\n", 1)[1].split("```", 1)[0]
    here = {line.replace("  # fmt: skip", "") for line in Path(__file__).read_text().splitlines()}
    shown = [line for line in block.splitlines() if line.strip()]
    assert len(shown) > 60
    assert [line for line in shown if line not in here] == ["experiment.register(WALK)"]


def test_its_help_labels_and_colours_are_its_own(monkeypatch, capsys):
    """What the command and figures show of an experiment come from it: every experiment's
    --sweep example is one of its own fields with values it accepts, a field it does not sweep
    is refused for that reason, each policy has a colour of its own, and the curves average
    over the experiment's window."""
    from jaxattn.app.cli import sweep_example
    from jaxattn.figures import plots
    from jaxattn.figures.labels import colors_of

    for name in experiment.names():
        exp = experiment.get(name)
        if not exp.sweepable:
            continue
        example = exp.sweep_example or sweep_example(exp)
        field, values = C.parse_sweep(exp.default_config(), example, exp.sweepable)
        assert field in exp.sweepable, name
        for v in values:
            exp.prepare(C.set_field(exp.default_config(), field, v))
    assert sweep_example(WALK) == "task.slip=0.3,0.6"
    assert main(["reproduce", "walk", "--sweep", "learner.lam=1,0.5"]) == 2
    err = capsys.readouterr().err
    assert "learner.lam = '1,0.5': not sweepable (this experiment does not sweep it)" in err
    names = ["sarsa1", "sarsa2", "proposed", "always_right", "wiggle"]
    colors = colors_of(names)
    assert len(set(colors.values())) == len(names) and colors["sarsa1"] == "tab:blue"
    seen = {}
    monkeypatch.setattr(plots, "success_curves", lambda *a, **k: seen.update(k))
    batch.curves(np.zeros((2, 5, 30), bool), names, "x.png", "", {}, window=10)
    assert seen["windows"] == (10, 1)
