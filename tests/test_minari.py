"""Minari datasets for real: one written by minari's own DataCollector read through `--data.dataset minari:ID`
(and by its folder), `make_play_data --format minari` read back by `minari.load_dataset` and by `--data.dataset`
(states and actions equal), FrankaKitchen-v1's observation layout, and one-line refusals for bad names that create
nothing. Every dataset lives under a MINARI_DATASETS_PATH in the test's tmp folder.

Cost: no compile. The `--data.dataset` reads run `experiments.rpl`'s CLI with its `main` replaced by the drivers'
own loading (`datasets.load_relay_data`), so flag parsing, the checks and the load are the real ones.
"""

from __future__ import annotations

import json
import sys

import gymnasium
import numpy as np
import pytest

minari = pytest.importorskip("minari")  # the test extra installs it: pip install -e '.[test]'

from synthetic import synthetic_play_data

from experiments import datasets, rpl
from experiments import make_play_data as M
from rpl_jax import kitchen_rules as KR
from rpl_jax import play_data as P


@pytest.fixture
def root(tmp_path, monkeypatch):
    """A fresh MINARI_DATASETS_PATH (not created: writers create it)."""
    path = tmp_path / "minari-datasets"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(path))
    return path


@pytest.fixture
def demos(tmp_path):
    """4 synthetic demos of 80 and 70 steps (rpl_jax.play_data .npz), path and PlayData."""
    path = synthetic_play_data(tmp_path / "play.npz")
    return path, P.load_play_data(path)


def loaded_by_the_cli(dataset: str, tmp_path, monkeypatch) -> P.PlayData:
    """`experiments.rpl --data.dataset=<dataset>` up to its play data: the real flags and checks, then the drivers'
    loading instead of training."""
    got = {}

    def load_only(config):
        _, got["play"], _, got["source"] = datasets.load_relay_data(config.data, log=lambda *a: None)

    monkeypatch.setattr(rpl, "main", load_only)
    rpl.cli([f"--data.dataset={dataset}", f"--data.cache-dir={tmp_path / 'cache'}", f"--run-dir={tmp_path / 'run'}",
             "--physics=c", "--no-video", "--no-progress"])
    assert got["source"] == dataset
    return got["play"]


class ReplayKitchen(gymnasium.Env):
    """FrankaKitchen-v1's spaces around recorded demos: reset(options={"demo": i}) starts demo i, each step shows
    the next recorded state (the last one again after the last action). Observations are built here, independently
    of rpl_jax.play_data's writer: positions in FrankaKitchen-v1's columns, random numbers where its velocities go
    (a reader taking the wrong columns would see them)."""

    def __init__(self, data: P.PlayData):
        self.observation_space, self.action_space = P.minari_spaces()
        self.data, self.rng = data, np.random.default_rng(5)

    def _obs(self):
        q = self.data.states[self.i, min(self.t, self.data.lengths[self.i] - 1)].astype(np.float64)
        v = self.rng.normal(size=29)
        goal = {t: q[list(KR.ELEMENT_INDICES[t])] for t in KR.ELEMENTS}
        return {"observation": np.concatenate([q[:9], v[:9], q[9:], v[9:]]), "achieved_goal": goal,
                "desired_goal": {t: np.asarray(KR.ELEMENT_GOALS[t], np.float64) for t in KR.ELEMENTS}}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.i, self.t = int(options["demo"]), 0
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        return self._obs(), 0.0, False, bool(self.t == self.data.lengths[self.i]), {}


def test_dataset_of_minari_datacollector_reads_through_data_dataset(root, demos, tmp_path, monkeypatch):
    _, data = demos
    env = minari.DataCollector(ReplayKitchen(data))
    for i in range(3):
        env.reset(options={"demo": i})
        for t in range(data.lengths[i]):
            _, _, terminated, truncated, _ = env.step(data.actions[i, t].astype(np.float64))
        assert truncated and not terminated
    with pytest.warns(UserWarning):  # minari's own: no permalink, no env spec
        env.create_dataset("tests/collected-v0", algorithm_name="replay", author="tests",
                           description="three synthetic demos replayed")
    assert minari.load_dataset("tests/collected-v0").total_episodes == 3

    for name in ("minari:tests/collected-v0", str(root / "tests" / "collected-v0")):
        play = loaded_by_the_cli(name, tmp_path, monkeypatch)
        assert play.num == 3 and play.generator == "minari:tests/collected-v0" and play.seed == -1
        np.testing.assert_array_equal(play.lengths, data.lengths[:3])
        for i in range(3):
            n = data.lengths[i]
            np.testing.assert_array_equal(play.states[i, :n], data.states[i, :n])
            np.testing.assert_array_equal(play.actions[i, :n], data.actions[i, :n])
        assert play.sequences == ((), (), ())  # DataCollector's episodes name no tasks


def test_make_play_data_format_minari_round_trip(root, demos, tmp_path, monkeypatch, capsys):
    path, data = demos
    config = M.tyro.cli(M.Config, args=["--from-data", str(path), "--format", "minari", "--out",
                                        "tests/play-v0"])
    M.main(config)
    assert "wrote 4 demos to Minari dataset minari:tests/play-v0" in capsys.readouterr().out

    ds = minari.load_dataset("tests/play-v0")  # minari's own reader
    obs_space, act_space = P.minari_spaces()
    assert ds.observation_space == obs_space and ds.action_space == act_space
    assert ds.total_episodes == 4 and ds.total_steps == int(data.lengths.sum())
    meta = ds.storage.metadata
    assert meta["algorithm_name"] == data.generator == meta["rpl_jax_generator"] and meta["rpl_jax_seed"] == data.seed
    for i, ep in enumerate(ds.iterate_episodes()):
        n = data.lengths[i]
        obs = ep.observations["observation"]
        assert obs.shape == (n + 1, P.OBS_SIZE) and ep.actions.shape == (n, 9)
        np.testing.assert_array_equal(obs[:n, :9], data.states[i, :n, :9])  # robot qpos
        np.testing.assert_array_equal(obs[:n, 18:39], data.states[i, :n, 9:])  # object qpos
        np.testing.assert_array_equal(obs[n], obs[n - 1])  # no state after the last action: the last repeated
        np.testing.assert_array_equal(ep.actions, data.actions[i, :n])
        np.testing.assert_array_equal(ep.observations["achieved_goal"]["kettle"][:n], data.states[i, :n, 23:])
        np.testing.assert_array_equal(ep.observations["desired_goal"]["microwave"][0], KR.ELEMENT_GOALS["microwave"])
        assert ep.truncations[-1] and not ep.truncations[:-1].any() and not ep.terminations.any()
    assert [m["tasks_to_complete"] for m in ds.storage.get_episode_metadata(range(4))] == \
        ["|".join(q) for q in data.sequences]

    play = loaded_by_the_cli("minari:tests/play-v0", tmp_path, monkeypatch)  # ours, through the flag
    for key in ("states", "actions", "lengths"):
        np.testing.assert_array_equal(getattr(play, key), getattr(data, key))
    assert (play.sequences, play.generator, play.seed) == (data.sequences, data.generator, data.seed)
    assert datasets.play_data_version(play) == datasets.play_data_version(data)  # the same RIL cache entries

    # Generated rather than converted: the same writer (generation replaced by the demos).
    monkeypatch.setattr(M, "generate", lambda *a, **k: (data, {"generated": 4, "kept": 4, "kept_fraction": 1.0,
                                                                 "seconds": 0.0}))
    M.main(M.Config(num=4, format="minari"))  # the default id
    assert minari.load_dataset(P.MINARI_ID).total_episodes == 4
    assert sorted(minari.list_local_datasets()) == sorted(["tests/play-v0", P.MINARI_ID])
    assert not [p for p in root.iterdir() if p.name.startswith(".")]  # the hidden staging folder is gone


def test_observation_layout_is_frankakitchen_v1s():
    # The spaces of our Gymnasium env, which mirrors FrankaKitchen-v1's (tests/test_gym_env.py).
    mujoco = pytest.importorskip("mujoco")
    from rpl_jax import gym_env, kitchen_model

    env = gym_env.FrankaKitchenMJXVectorEnv(1)
    assert (env.single_observation_space, env.single_action_space) == P.minari_spaces()
    # Velocities: MuJoCo's own finite difference of the positions over one 0.08 s control step, the kettle's free
    # joint (quaternion) included.
    model = kitchen_model.build_model()
    rng = np.random.default_rng(0)
    q = KR.INIT_QPOS + 0.05 * rng.standard_normal((3, 30))
    q[:, 26:30] /= np.linalg.norm(q[:, 26:30], axis=1, keepdims=True)
    v = P.state_velocities(q)
    np.testing.assert_array_equal(v[0], 0.0)
    for t in (1, 2):
        ref = np.zeros(model.nv)
        mujoco.mj_differentiatePos(model, ref, P.CONTROL_DT, q[t - 1], q[t])
        np.testing.assert_allclose(v[t], ref, atol=1e-9)
    obs = P.minari_observations(q.astype(np.float32))
    np.testing.assert_allclose(obs["observation"][:3, 9:18], v[:, :9], atol=1e-5)
    # Rewards as FrankaKitchen-v1's: a task counts once, on the step whose next state completes it.
    states = np.repeat(KR.INIT_QPOS[None], 5, 0)
    states[3:, 22] = KR.ELEMENT_GOALS["microwave"][0]
    np.testing.assert_array_equal(P.minari_rewards(states, ("microwave", "kettle")), [0, 0, 1, 0, 0])


def _corrupt(root):
    data = root / "tests" / "broken-v0" / "data"
    data.mkdir(parents=True)
    (data / "metadata.json").write_text("{not json")
    return "minari:tests/broken-v0"


BAD_NAMES = {
    "malformed id": (lambda root: "minari:no-version", ("not a Minari dataset id", "expected", "minari:")),
    "missing id": (lambda root: "minari:tests/missing-v0", ("no Minari dataset tests/missing-v0", "minari download")),
    "not a dataset folder": (lambda root: str(root.parent), ("is not a file", "Minari dataset")),
    "bare id": (lambda root: "tests/missing-v0", ("does not exist", "minari:tests/missing-v0")),
    "corrupt dataset": (_corrupt, ("unreadable Minari dataset", "expected")),
}


@pytest.mark.parametrize("case", list(BAD_NAMES))
def test_bad_minari_names_are_one_line_and_create_nothing(case, root, tmp_path, monkeypatch, capsys):
    name = BAD_NAMES[case][0](root)
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    monkeypatch.setattr(rpl, "main", lambda config: pytest.fail("reached main"))
    with pytest.raises(SystemExit) as err:
        rpl.cli([f"--data.dataset={name}", f"--data.cache-dir={tmp_path / 'cache'}",
                 f"--run-dir={tmp_path / 'run'}", "--physics=c"])
    assert err.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: --data.dataset") and name in lines[0], lines
    for word in BAD_NAMES[case][1]:
        assert word in lines[0], (word, lines[0])
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before  # MINARI_DATASETS_PATH too


def test_make_play_data_checks_its_minari_out_before_generating(root, demos, monkeypatch):
    path, _ = demos
    monkeypatch.setattr(M, "generate", lambda *a, **k: pytest.fail("generated before checking --out"))
    for out, words in (("play.npz", "not a Minari dataset id"), ("tests/x", "not a Minari dataset id")):
        with pytest.raises(SystemExit, match=words):
            M.main(M.Config(num=2, format="minari", out=out))
    with pytest.raises(SystemExit, match="add --format minari"):
        M.main(M.Config(num=2, out="minari:tests/x-v0"))
    with pytest.raises(SystemExit, match="--format must be one of"):
        M.main(M.Config(num=2, format="parquet"))
    with pytest.raises(SystemExit, match=r"--workers must be >= 0 \(0: one per core\), got -1"):
        M.main(M.Config(num=2, workers=-1))
    assert not root.exists()
    M.main(M.Config(from_data=str(path), format="minari", out="minari:tests/x-v0"))  # "minari:" is optional
    with pytest.raises(SystemExit, match="already exists"):
        M.main(M.Config(num=2, format="minari", out="tests/x-v0"))
    monkeypatch.setitem(sys.modules, "minari", None)  # as if not installed
    with pytest.raises(SystemExit, match="needs the minari package"):
        M.main(M.Config(num=2, format="minari", out="tests/y-v0"))
    with pytest.raises(ValueError, match="needs the minari package"):
        P.load_minari("minari:tests/x-v0")
    assert json.loads((root / "tests" / "x-v0" / "data" / "metadata.json").read_text())["total_episodes"] == 4
