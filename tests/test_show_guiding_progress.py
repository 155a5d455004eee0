"""`jaxattn show guiding` shows its progress: the bar names the compiling stage, each
episode and each figure, and reaches its total; without progress nothing is printed. The arena
is stubbed (the real command takes a minute or more: it is run by hand, README)."""

from pathlib import Path

from jaxattn.experiments import show_guiding as S


def _stub(monkeypatch, calls):
    def run_episode(params, key, policy, max_primitives, step=None, on_primitive=None):
        calls.append(("episode", max_primitives, step is not None))
        for _ in range(3):  # an episode that ends after 3 primitives
            on_primitive()
        return {"stub": True}

    def figure(name):
        def draw(*args):
            calls.append(("figure", name))
            return args[-1]

        return draw

    monkeypatch.setattr(S, "run_episode", run_episode)
    monkeypatch.setattr(S, "force_field_figure", figure("force_field"))
    monkeypatch.setattr(S, "episode_figure", figure("episode"))
    monkeypatch.setattr(S, "camera_figure", figure("camera"))


def test_show_guiding_progress(tmp_path, monkeypatch, capsys):
    calls = []
    _stub(monkeypatch, calls)
    paths = S.main(tmp_path, progress=True)
    assert [Path(p).name for p in paths] == ["force_field.png", "episode.png", "camera.png"]
    # one jitted step shared by both episodes (one compilation, not two)
    assert calls[:2] == [("episode", 40, True), ("episode", 80, True)]
    err = capsys.readouterr().err
    assert "compiling the arena step" in err
    for stage in ("random primitives", "scripted guiding", "force_field.png", "camera.png"):
        assert stage in err, stage
    total = sum(S.PRIMITIVES.values()) + 3
    assert f"{total}/{total}" in err
    S.main(tmp_path, progress=False)
    assert capsys.readouterr().err == ""
