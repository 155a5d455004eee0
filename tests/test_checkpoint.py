"""Orbax Q-table checkpoints: bit-exact round trip, clear refusals, in-call snapshots."""

import json

import numpy as np
import pytest

from jaxattn.app import config as C
from jaxattn.app.runs import train_capture
from jaxattn.files import checkpoint as ckpt

NAMES = ("sarsa1", "sarsa2", "proposed")


def _cfg(trials, snapshots, sigma2=0.0225):
    return C.CaptureExperiment(
        task=C.CaptureConfig(sigma2=sigma2),
        run=C.RunConfig(sets=2, trials=trials, chunk=50),
        checkpoint=C.CheckpointConfig(trials=snapshots),
    )


@pytest.fixture(scope="module")
def trained():
    """120 trials with snapshots after 70 (inside the second chunk of 50) and at the end."""
    cfg = _cfg(120, (70, 120))
    return cfg, train_capture(cfg)


def _meta(cfg, trial):
    return {
        "kind": "snapshot",
        "config": C.to_dict(C.resolve(cfg)),
        "names": list(NAMES),
        "trial": trial,
    }


def _bits(a):
    a = np.ascontiguousarray(a)
    return a.dtype.str, a.shape, a.view(np.uint8).tobytes()


def test_round_trip_is_bit_for_bit(trained, tmp_path):
    cfg, result = trained
    tables = result.snapshots[70]
    path = ckpt.save(tmp_path / "trial_70", ckpt.snapshot_arrays(tables, NAMES), _meta(cfg, 70))
    back = ckpt.load(path, expect_config=C.to_dict(C.resolve(cfg)))
    assert back.trial == 70 and tuple(back.meta["names"]) == NAMES
    got = ckpt.tables_by_learner(back, NAMES)
    for k, (g, t) in enumerate(zip(got, tables, strict=True)):
        assert g.shape == (2, 3, t.shape[-2], 3)  # [S, L, cells_k, A]
        assert _bits(g) == _bits(t[0]), f"layer {k + 1}"
    assert np.count_nonzero(got[1][:, 2]) > 0  # the proposed learner learned something

    # Values a float round trip could lose: -0.0, NaN payloads, infinities, subnormals.
    odd = np.array([-0.0, 0.0, np.inf, -np.inf, 1e-45, -3e-40, np.float32(0.1)], np.float32)
    odd = np.concatenate([odd, np.frombuffer(b"\x01\x00\xc0\x7f", np.float32)])  # NaN payload 1
    arrays = {"tables": {"x": {"layer1": odd.reshape(2, 4, 1)}}}
    back = ckpt.load(ckpt.save(tmp_path / "odd", arrays, {"trial": 0}))
    assert _bits(back.tables["x"]["layer1"]) == _bits(odd.reshape(2, 4, 1))


def test_foreign_config_and_damaged_checkpoints_are_refused(trained, tmp_path):
    cfg, result = trained
    arrays = ckpt.snapshot_arrays(result.snapshots[120], NAMES)
    good = ckpt.save(tmp_path / "good", arrays, _meta(cfg, 120))

    other = C.to_dict(C.resolve(_cfg(120, (70, 120), sigma2=0.15)))
    with pytest.raises(ckpt.CheckpointError) as err:
        ckpt.load(good, expect_config=other)
    assert str(err.value) == (
        f"{good}: written by another config (task.sigma2: saved 0.0225, expected 0.15)"
    )

    with pytest.raises(ckpt.CheckpointError, match="no checkpoint folder"):
        ckpt.load(tmp_path / "missing")

    # Truncate the largest data file (a table's bytes): refused, never read as numbers.
    data = ckpt.save(tmp_path / "truncated", arrays, _meta(cfg, 120))
    biggest = max(
        (p for p in (data / "state").rglob("*") if p.is_file()), key=lambda p: p.stat().st_size
    )
    size = biggest.stat().st_size
    assert size > 1_000  # the tables, not a small index file
    biggest.write_bytes(biggest.read_bytes()[: size // 2])
    with pytest.raises(ckpt.CheckpointError, match=r"truncated: state/.* is damaged \(digest"):
        ckpt.load(data)

    # Truncate the JSON metadata: refused too.
    meta = ckpt.save(tmp_path / "cut_meta", arrays, _meta(cfg, 120))
    text = (meta / "meta" / "metadata").read_text()
    json.loads(text)
    (meta / "meta" / "metadata").write_text(text[: len(text) // 2])
    for read in (ckpt.load, ckpt.read_meta):
        with pytest.raises(ckpt.CheckpointError, match="cut_meta: meta/metadata is damaged"):
            read(meta)

    # An edited meta whose file list is made to match: its own digest refuses it (a resume
    # steered to another trial would train on the wrong tables).
    edited = ckpt.save(tmp_path / "edited", arrays, _meta(cfg, 120))
    text = (edited / "meta" / "metadata").read_text()
    assert '"trial": 120' in text
    (edited / "meta" / "metadata").write_text(text.replace('"trial": 120', '"trial": 119'))
    ckpt._write_file_list(edited)
    for read in (ckpt.load, ckpt.read_meta):
        with pytest.raises(ckpt.CheckpointError, match="edited: its meta is corrupt or edited"):
            read(edited)

    # A file missing, or the file list itself: refused before orbax reads anything.
    gone = ckpt.save(tmp_path / "gone", arrays, _meta(cfg, 120))
    (gone / "meta" / "metadata").unlink()
    with pytest.raises(ckpt.CheckpointError, match="gone: incomplete checkpoint .meta/metadata"):
        ckpt.load(gone)
    (gone / ckpt.FILES).unlink()
    with pytest.raises(ckpt.CheckpointError, match=f"gone: incomplete checkpoint .{ckpt.FILES}"):
        ckpt.load(gone)

    # Same size, one value changed: the digest catches it.
    flipped = ckpt.save(tmp_path / "flipped", arrays, _meta(cfg, 120))
    biggest = max(
        (p for p in (flipped / "state").rglob("*") if p.is_file()), key=lambda p: p.stat().st_size
    )
    raw = bytearray(biggest.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    biggest.write_bytes(bytes(raw))
    with pytest.raises(ckpt.CheckpointError, match="flipped: state/.* is damaged"):
        ckpt.load(flipped)
    ckpt._write_file_list(flipped)  # the list made to match: the arrays' digests still refuse
    with pytest.raises(
        ckpt.CheckpointError, match="flipped: (unreadable checkpoint|array .* is corrupt)"
    ):
        ckpt.load(flipped)

    # The undamaged one still loads.
    assert ckpt.load(good, expect_config=C.to_dict(C.resolve(cfg))).trial == 120


def test_snapshot_inside_the_run_equals_a_run_stopped_there(trained):
    """The tables copied after trial 70 of a 120-trial run (mid-chunk) equal, bit for bit, the
    final tables of a separate 70-trial run; and they are not the final tables."""
    _, result = trained
    short = train_capture(_cfg(70, (70,)))
    assert sorted(result.snapshots) == [70, 120]
    for k, (snap, final, alone) in enumerate(
        zip(result.snapshots[70], result.tables, short.tables, strict=True)
    ):
        assert _bits(snap) == _bits(alone), f"layer {k + 1}"
        assert _bits(result.snapshots[120][k]) == _bits(final)
        assert not np.array_equal(snap, final)
    np.testing.assert_array_equal(short.success, result.success[..., :70])
