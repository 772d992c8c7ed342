"""Scripted play in C MuJoCo: each primitive, chains of four within 280 steps, randomisation, gates, MJX smoke."""

import itertools

import numpy as np
import pytest

from rpl_jax import kitchen_rules as KR
from rpl_jax import kitchen_model
from rpl_jax import play_generation as PG
from rpl_jax import scripted as S
from rpl_jax.kitchen_c import CKitchen

# Every consecutive pair of elements in the 23 sequences (20 transitions).
TRANSITIONS = sorted({pair for seq in KR.SEQUENCES for pair in itertools.pairwise(seq)})


@pytest.fixture(scope="module")
def model():
    return kitchen_model.build_model()


def _arm(model, seed):
    rng = np.random.default_rng(seed)
    sim = CKitchen(model, 0.01, 0.0005, seed)
    return S._Arm(sim, S._draw_style(rng), rng, S.ControllerConfig(), S.MAX_STEPS, sim.reset())


def _done(qpos, name):
    return bool(S.element_done(qpos)[KR.ELEMENTS.index(name)])


def _replay(model, actions, seed):
    """Open-loop replay with fresh observation noise -> true qpos after the last action."""
    sim = CKitchen(model, 0.01, 0.0005, seed)
    sim.reset()
    return sim.rollout(np.asarray(actions, np.float64))[-1]


@pytest.mark.parametrize("name", KR.ELEMENTS)
def test_primitive_from_initial_state(model, name):
    for seed in range(2):
        arm = _arm(model, seed)
        S.PRIMITIVES[name](arm)
        assert _done(arm.d.qpos, name), (name, seed)
        assert arm.t <= 95, (name, seed, arm.t)
        assert _done(_replay(model, arm.actions, seed + 100), name), ("replay", name, seed)


@pytest.mark.parametrize("first,second", TRANSITIONS)
def test_primitive_after_another(model, first, second):
    """The second element completes and the first stays completed, closed loop and in open-loop replay."""
    arm = _arm(model, 3)
    S.PRIMITIVES[first](arm)
    S.PRIMITIVES[second](arm)
    for qpos in (arm.d.qpos, _replay(model, arm.actions, 103)):
        assert _done(qpos, first) and _done(qpos, second), (first, second)


def test_chain_of_four_within_280(model):
    """Every one of the 23 chains completes closed loop within 280 steps; the open-loop replay gate (fresh
    observation noise) keeps nearly all: ~3 % of demos drop over 400 (BENCHMARKS.md), here 21 of 23 at seed 0,
    mostly a grasp missed late in a chain."""
    replayed = []
    for seq in KR.SEQUENCES:
        demo = S.run_sequence(model, seq, 0)
        assert len(demo.actions) <= S.MAX_STEPS and demo.states.shape == (len(demo.actions), 30)
        assert demo.success, seq
        replayed.append(S.replay_c(model, demo.actions, seq, seed=7))
    assert sum(replayed) >= len(replayed) - 2, replayed


def test_demos_of_one_sequence_differ(model):
    a = S.run_sequence(model, KR.SEQUENCES[15], 0)
    b = S.run_sequence(model, KR.SEQUENCES[15], 1)
    c = S.run_sequence(model, KR.SEQUENCES[15], 0)
    n = min(len(a.actions), len(b.actions))
    assert np.abs(a.actions[:n] - b.actions[:n]).mean() > 1e-2
    np.testing.assert_array_equal(a.actions, c.actions)


def test_completed_in_order():
    done = np.zeros((4, 7), bool)
    seq = ("kettle", "light switch")
    done[1:, KR.ELEMENTS.index("kettle")] = True
    done[3:, KR.ELEMENTS.index("light switch")] = True
    assert S.completed_in_order(done, seq)
    assert not S.completed_in_order(done, seq[::-1])
    done[3, KR.ELEMENTS.index("kettle")] = False
    assert not S.completed_in_order(done, seq)


def test_generate_in_worker_processes_gives_the_same_data(model):
    """Slots are seeded by (seed, slot, attempt): two worker processes make the serial run's data, array for array,
    and the same report counts."""
    serial, r1 = PG.generate_play_data(3, 1, model=model, max_tries=2)
    parallel, r2 = PG.generate_play_data(3, 1, max_tries=2, workers=2)
    for name in ("states", "actions", "lengths"):
        np.testing.assert_array_equal(getattr(serial, name), getattr(parallel, name))
    assert serial.sequences == parallel.sequences and r1["per_sequence"] == r2["per_sequence"]
    assert (r1["generated"], r1["kept"]) == (r2["generated"], r2["kept"])
    with pytest.raises(ValueError, match="pass model=None"):
        PG.generate_play_data(1, 0, model=model, workers=2)


def test_generate_and_c_gate(model):
    """One demo per sequence, no retries: nearly all pass the open-loop replay gate."""
    data, report = PG.generate_play_data(23, 0, model=model, max_tries=1)
    assert report["generated"] == 23 and data.states.shape[1:] == (S.MAX_STEPS, 30)
    assert sum(report["per_sequence"].values()) == report["kept"] == data.num
    assert report["kept_fraction"] >= 0.9, report
    assert data.lengths.max() <= S.MAX_STEPS
    for i in range(data.num):
        n = data.lengths[i]
        np.testing.assert_array_equal(data.actions[i, n:], 0)


def test_mjx_gated_keeps_passing_demos_with_their_mjx_states(monkeypatch):
    from rpl_jax import play_data as P

    rng = np.random.default_rng(0)
    seqs = [KR.SEQUENCES[0], KR.SEQUENCES[1], KR.SEQUENCES[2]]
    data = P.make_play_data([rng.normal(size=(5, 30)).astype(np.float32) for _ in seqs],
                            [rng.uniform(-1, 1, (5, 9)).astype(np.float32) for _ in seqs], seqs, "test-v0", 3)
    mjx_states = rng.normal(size=data.states.shape).astype(np.float32)
    monkeypatch.setattr(PG, "verify_in_mjx", lambda env, st, ac, ln, sq, seed=0: (np.array([True, False, True]),
                                                                                 mjx_states))
    gated, kept = PG.mjx_gated(None, data)
    assert kept.tolist() == [True, False, True]
    assert gated.num == 2 and gated.sequences == (seqs[0], seqs[2])
    np.testing.assert_array_equal(gated.states, mjx_states[[0, 2]])  # the training physics' states, not C's
    np.testing.assert_array_equal(gated.actions, data.actions[[0, 2]])
    assert gated.generator == "test-v0+mjx-gate" and gated.seed == 3
    monkeypatch.setattr(PG, "verify_in_mjx", lambda *a, **k: (np.zeros(3, bool), mjx_states))
    with pytest.raises(RuntimeError, match="no demo of 3 passed the MJX gate"):
        PG.mjx_gated(None, data)


def test_make_play_data_from_existing_file(tmp_path):
    from experiments import make_play_data as M
    from rpl_jax import play_data as P

    rng = np.random.default_rng(1)
    seqs = [KR.SEQUENCES[3], KR.SEQUENCES[4]]
    data = P.make_play_data([rng.normal(size=(4, 30)).astype(np.float32) for _ in seqs],
                            [rng.uniform(-1, 1, (4, 9)).astype(np.float32) for _ in seqs], seqs, "test-v0", 5)
    src, dst = tmp_path / "in.npz", tmp_path / "out.npz"
    P.save_play_data(src, data)
    report = M.main(M.Config(from_data=str(src), out=str(dst)))
    assert report["kept"] == 2
    again = P.load_play_data(dst)
    np.testing.assert_array_equal(again.actions, data.actions)
    assert again.sequences == data.sequences


def test_make_play_data_checks_out_before_generating(tmp_path, monkeypatch):
    from experiments import make_play_data as M

    def no_generation(*a, **k):
        raise AssertionError("generated before checking --out")

    monkeypatch.setattr(M, "generate", no_generation)
    with pytest.raises(SystemExit, match="is a folder"):
        M.main(M.Config(num=2, out=str(tmp_path)))
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(SystemExit, match="cannot create its folder"):
        M.main(M.Config(num=2, out=str(blocker / "sub" / "p.npz")))
    assert blocker.read_text() == "x"
