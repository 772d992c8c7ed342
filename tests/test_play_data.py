"""PlayData format, save/load round trip, D4RL/Minari loaders and their error messages."""

import sys

import h5py
import numpy as np
import pytest

from rpl_jax import play_data as P


def _data(n=3, t=5):
    rng = np.random.default_rng(0)
    states = [rng.normal(size=(k, 30)).astype(np.float32) for k in (t, t - 2, 1)][:n]
    actions = [rng.uniform(-1, 1, (len(s), 9)).astype(np.float32) for s in states]
    seqs = [("kettle", "bottom burner", "hinge cabinet", "slide cabinet")] * n
    return P.make_play_data(states, actions, seqs, "test-v0", 7)


def test_padding_and_mask():
    d = _data()
    assert d.states.shape == (3, 5, 30) and d.actions.shape == (3, 5, 9)
    np.testing.assert_array_equal(d.lengths, [5, 3, 1])
    np.testing.assert_array_equal(d.states[1, 3:], np.repeat(d.states[1, 2:3], 2, 0))
    assert (d.actions[1, 3:] == 0).all()
    np.testing.assert_array_equal(d.valid_mask().sum(1), [5, 3, 1])


def test_round_trip(tmp_path):
    d = _data()
    P.save_play_data(tmp_path / "p.npz", d)
    e = P.load_play_data(tmp_path / "p.npz")
    np.testing.assert_array_equal(d.states, e.states)
    np.testing.assert_array_equal(d.actions, e.actions)
    np.testing.assert_array_equal(d.lengths, e.lengths)
    assert e.sequences == d.sequences and e.generator == "test-v0" and e.seed == 7


def test_bad_npz(tmp_path):
    np.savez(tmp_path / "a.npz", states=np.zeros((1, 2, 30)))
    with pytest.raises(ValueError, match="lacks keys"):
        P.load_play_data(tmp_path / "a.npz")
    d = _data()
    P.save_play_data(tmp_path / "b.npz", d)
    f = dict(np.load(tmp_path / "b.npz"))
    f["format_version"] = np.int32(99)
    np.savez(tmp_path / "c.npz", **f)
    with pytest.raises(ValueError, match="version 99"):
        P.load_play_data(tmp_path / "c.npz")
    f["format_version"] = np.int32(P.FORMAT_VERSION)
    f["states"] = np.zeros((3, 5, 29), np.float32)
    np.savez(tmp_path / "d.npz", **f)
    with pytest.raises(ValueError, match="states must be"):
        P.load_play_data(tmp_path / "d.npz")
    (tmp_path / "e.npz").write_text("not a zip")
    with pytest.raises(ValueError, match="not a play-data"):
        P.load_play_data(tmp_path / "e.npz")


def test_validation_errors():
    d = _data()
    with pytest.raises(ValueError, match="lengths must lie"):
        P.PlayData(d.states, d.actions, np.array([5, 3, 9]), d.sequences, "x", 0)
    with pytest.raises(ValueError, match="unknown element"):
        P.PlayData(d.states, d.actions, d.lengths, (("toaster",),) * 3, "x", 0)
    with pytest.raises(ValueError, match="disagree"):
        P.PlayData(d.states, d.actions[:, :4], d.lengths, d.sequences, "x", 0)


def _write_d4rl(path, obs_cols=60, act_cols=9, t=7, ends=(2, 6), key="terminals"):
    with h5py.File(path, "w") as f:
        f["observations"] = np.arange(t * obs_cols, dtype=np.float32).reshape(t, obs_cols)
        f["actions"] = np.ones((t, act_cols), np.float32)
        flag = np.zeros(t, bool)
        flag[list(ends)] = True
        f[key] = flag


def test_d4rl_loader(tmp_path):
    _write_d4rl(tmp_path / "k.hdf5")
    d = P.load_d4rl_hdf5(tmp_path / "k.hdf5")
    np.testing.assert_array_equal(d.lengths, [3, 4])
    assert d.states.shape == (2, 4, 30)
    np.testing.assert_array_equal(d.states[1, 0], np.arange(3 * 60, 3 * 60 + 30))
    _write_d4rl(tmp_path / "t.hdf5", ends=(3,), key="timeouts")
    np.testing.assert_array_equal(P.load_d4rl_hdf5(tmp_path / "t.hdf5").lengths, [4, 3])


def test_d4rl_errors(tmp_path):
    _write_d4rl(tmp_path / "a.hdf5", act_cols=8)
    with pytest.raises(ValueError, match="actions must be"):
        P.load_d4rl_hdf5(tmp_path / "a.hdf5")
    _write_d4rl(tmp_path / "b.hdf5", obs_cols=20)
    with pytest.raises(ValueError, match="observations must be"):
        P.load_d4rl_hdf5(tmp_path / "b.hdf5")
    with h5py.File(tmp_path / "c.hdf5", "w") as f:
        f["observations"] = np.zeros((3, 60))
        f["actions"] = np.zeros((3, 9))
    with pytest.raises(ValueError, match="neither 'terminals' nor 'timeouts'"):
        P.load_d4rl_hdf5(tmp_path / "c.hdf5")
    with h5py.File(tmp_path / "d.hdf5", "w") as f:
        f["observations"] = np.zeros((3, 60))
    with pytest.raises(ValueError, match="lacks dataset 'actions'"):
        P.load_d4rl_hdf5(tmp_path / "d.hdf5")
    with h5py.File(tmp_path / "e.hdf5", "w") as f:
        f["observations"] = np.zeros((3, 60))
        f["actions"] = np.zeros((3, 9))
        f["terminals"] = np.zeros(4, bool)
    with pytest.raises(ValueError, match="terminals must be"):
        P.load_d4rl_hdf5(tmp_path / "e.hdf5")
    (tmp_path / "f.hdf5").write_text("garbage")
    with pytest.raises(ValueError, match="not an HDF5"):
        P.load_d4rl_hdf5(tmp_path / "f.hdf5")


def test_minari_missing_is_one_valueerror(tmp_path, monkeypatch):
    # Without the minari package (as if not installed): one ValueError naming it, for the drivers' one-line errors.
    data = tmp_path / "D4RL" / "kitchen" / "mixed-v2" / "data"
    data.mkdir(parents=True)
    (data / "metadata.json").write_text("{}")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    monkeypatch.setitem(sys.modules, "minari", None)
    with pytest.raises(ValueError, match="needs the minari package"):
        P.load_minari("minari:D4RL/kitchen/mixed-v2")


def test_save_makes_folders_and_keeps_old_file_on_failure(tmp_path, monkeypatch):
    d = _data()
    path = tmp_path / "new" / "deeper" / "p.npz"
    P.save_play_data(path, d)  # parent folders made, not a FileNotFoundError after generation
    np.testing.assert_array_equal(P.load_play_data(path).states, d.states)
    noext = tmp_path / "plain"
    P.save_play_data(noext, d)  # the name given, not "plain.npz"
    assert noext.exists() and not (tmp_path / "plain.npz").exists()

    def dies_mid_write(f, **arrays):
        f.write(b"PK partial")
        raise OSError("disk full")

    monkeypatch.setattr(P.np, "savez_compressed", dies_mid_write)
    with pytest.raises(OSError, match="disk full"):
        P.save_play_data(path, d)
    monkeypatch.undo()
    np.testing.assert_array_equal(P.load_play_data(path).states, d.states)  # the saved file survives
    with pytest.raises(ValueError, match="is a folder"):
        P.save_play_data(tmp_path, d)
    assert sorted(p.name for p in path.parent.iterdir()) == ["p.npz"]  # no temporary left behind
