"""The play data of a run: the dataset flags (`DataConfig`), reading any dataset, the generated-play cache, and the
relay-relabelled data and goals the drivers train and evaluate on.

Generated scripted play (`rpl_jax.play_generation`) is cached under `DEFAULT_CACHE` (or `--data.cache-dir`),
keyed by generator version, physics, scene, seed and size, and written atomically: a parallel run sees the whole
file or none. Every reader failure is one ValueError naming the dataset and what was expected.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import os
import time
from pathlib import Path
from typing import Literal, get_args

from experiments import xla_flags  # noqa: F401 (before any device use)

import jax
import jax.numpy as jnp
import numpy as np

from experiments.physics import PHYSICS, Physics
from experiments.physics import resolve as resolve_physics
from rpl_jax import kitchen_rules as KR
from rpl_jax.relabel import make_relay_data


DEFAULT_CACHE = Path(os.environ.get("RPL_CACHE", Path.home() / ".cache" / "rpl_jax"))


GoalState = Literal["play", "init"]
GOAL_STATES = get_args(GoalState)
Scene = Literal["edited", "stock"]
SCENES = get_args(Scene)


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Play data and relay relabelling.

    Attributes:
      dataset: a play-data .npz (rpl_jax.play_data), a D4RL kitchen .hdf5, or a Minari dataset: minari:ID (ID a
        local dataset under $MINARI_DATASETS_PATH, default ~/.minari/datasets, e.g. minari:D4RL/kitchen/mixed-v2)
        or its folder; empty: scripted play, generated once into the cache.
      num_demos: scripted demo slots to generate (the kept demos can be fewer).
      data_seed: seed of the scripted generator.
      cache_dir: cache folder for generated play data and trained RIL policies.
      w_low: W_l, low-level relabelling window (30 in the paper).
      w_high: W_h, high-level window (260 in the paper).
      goal_state: the goal state handed to the policies for a compound goal: "play" is the mean final state of
        the play demos that did it (`kitchen_rules.play_goal`; the initial-state goal for one no demo did), "init" the
        initial state with the goal's elements at their targets (`kitchen_rules.make_goal`). Success is judged on the
        element targets either way; "play" is what relabelled training goals look like (measured: BENCHMARKS.md,
        "Why Table 1 was 0 %").
      physics: where generated play is made: "mjx" runs the controller closed loop in KitchenEnv (the training
        physics; 96 % of demos pass the KitchenEnv replay gate, ~3.5 minutes for 400 on one GPU), "c" in C MuJoCo
        (minutes on a CPU, where MJX is too slow; ~70 % of those demos also complete in KitchenEnv), "auto" picks
        "mjx" when JAX runs on a GPU or TPU and "c" otherwise.
      scene: the model generated play is made on: "edited" (the package's edited kitchen) or "stock"
        (FrankaKitchen-v1's own model and physics, in C MuJoCo whatever `physics` says: demos that replay in the
        stock env; use it with `--env.model.scene stock`).
    """

    dataset: str = ""
    num_demos: int = 400
    data_seed: int = 0
    cache_dir: str = str(DEFAULT_CACHE)
    w_low: int = 30
    w_high: int = 260
    physics: Physics = "auto"
    goal_state: GoalState = "play"
    scene: Scene = "edited"

    def __post_init__(self):
        if self.physics not in PHYSICS:
            raise ValueError(f"--data.physics must be one of {list(PHYSICS)}, got {self.physics!r}")
        if self.scene not in SCENES:
            raise ValueError(f"--data.scene must be one of {list(SCENES)}, got {self.scene!r}")
        if self.goal_state not in GOAL_STATES:
            raise ValueError(f"--data.goal-state must be one of {list(GOAL_STATES)}, got {self.goal_state!r}")


def resolve_play_physics(physics: str) -> str:
    """"auto" -> "mjx" on an accelerator (closed loop in the training physics), "c" on a CPU (MJX is too slow there)."""
    if physics not in PHYSICS:
        raise ValueError(f"play-data physics must be one of {list(PHYSICS)}, got {physics!r}")
    return resolve_physics(physics)


def play_data_cache_path(num: int, seed: int, cache_dir: str | Path = DEFAULT_CACHE, physics: str = "c",
                         scene: str = "edited") -> Path:
    from rpl_jax import scripted

    tag = ("" if physics == "c" else f"-{physics}") + ("" if scene == "edited" else f"-{scene}")
    return Path(cache_dir) / "play_data" / f"{scripted.GENERATOR_VERSION}{tag}-seed{seed}-num{num}.npz"


def load_or_generate_play_data(dataset: str | None, num: int, seed: int,
                               cache_dir: str | Path = DEFAULT_CACHE, log=print, physics: str = "c",
                               scene: str = "edited"):
    """The play data of a run: `dataset` if given (see `read_dataset`: a play-data .npz, a D4RL .hdf5 or a Minari
    dataset), else
    scripted play generated once into the cache (keyed by generator version, physics, scene, seed and num) and
    reused. `physics` ("c", "mjx" or "auto", see `resolve_play_physics`) says where generated play is made, `scene`
    on which model ("stock": FrankaKitchen-v1's own, always in C MuJoCo).

    Returns:
      (PlayData, source: the path it was read from).
    """
    from rpl_jax import play_data

    if dataset:
        return read_dataset(dataset), str(dataset)
    physics = "c" if scene == "stock" else resolve_play_physics(physics)
    path = play_data_cache_path(num, seed, cache_dir, physics, scene)
    if path.exists():
        return play_data.load_play_data(path), str(path)
    t0 = time.time()
    from rpl_jax.play_generation import generate  # mjx play is also replay-gated

    data, report = generate(num, seed, physics, verify_mjx=physics == "mjx", log=log, scene=scene,
                            mjx=mjx_play() if physics == "mjx" else None)
    play_data.save_play_data(path, data)  # atomic: a parallel run sees the whole file or none
    log(f"generated {data.num} scripted demos in {physics} ({report['kept']}/{report['generated']} kept"
        + (f", {report['mjx_kept']} after the KitchenEnv replay gate" if "mjx_kept" in report else "")
        + f") in {time.time() - t0:.1f}s -> {path}")
    return data, str(path)


def mjx_play():
    """A fresh KitchenEnv and its play programs, jitted here (`play_generation.MJXPlay`: closed-loop generation and
    the replay gate; each compiles on its first call): for `play_generation.generate` and `gate_in_mjx`."""
    from rpl_jax import play_generation, scripted_mjx

    env = play_generation.kitchen_env()
    return play_generation.MJXPlay(env=env, fns=scripted_mjx.BatchFns(*map(jax.jit, scripted_mjx.batch_fns(env))),
                                   replay=jax.jit(play_generation.mjx_replay(env)))


def read_dataset(dataset: str | Path):
    """The PlayData of a dataset, read and validated whole: "minari:ID" (a local Minari dataset, under
    $MINARI_DATASETS_PATH or ~/.minari/datasets) or a Minari dataset's folder (`play_data.load_minari`), a .hdf5 /
    .h5 file (D4RL kitchen), any other file an rpl_jax.play_data .npz. Anything missing, unreadable or malformed
    raises one ValueError (FileNotFoundError if missing) naming the dataset and what was expected, and creates
    nothing: the drivers call this in their checks, before they create a run directory, and the read is memoised
    per version of the file (a Minari dataset: of its metadata.json, which minari rewrites on every change), so
    that the run itself does not read it again."""
    from rpl_jax import play_data

    if play_data.is_minari_name(dataset):
        data = play_data.minari_data_path(dataset)
        stat = (data / "metadata.json").stat()
        return _read_dataset("minari", str(data.resolve()), str(dataset), stat.st_mtime_ns, stat.st_size)
    path = Path(dataset)
    if not path.exists():
        raise FileNotFoundError(f"dataset {path} does not exist"
                                + (f" (a Minari dataset id is written {play_data.MINARI_PREFIX}{path})"
                                   if play_data.is_minari_id(str(path)) else ""))
    if not path.is_file():
        raise ValueError(f"dataset {path} is not a file; expected a play-data .npz (rpl_jax.play_data), a D4RL "
                         f".hdf5, or a Minari dataset ({play_data.MINARI_PREFIX}ID or a folder holding "
                         "data/metadata.json)")
    stat = path.stat()
    kind = "d4rl" if path.suffix in (".hdf5", ".h5") else "npz"
    return _read_dataset(kind, str(path.resolve()), str(path), stat.st_mtime_ns, stat.st_size)


@functools.lru_cache(maxsize=2)
def _read_dataset(kind: str, resolved: str, shown: str, mtime_ns: int, size: int):
    """`read_dataset` of one version (path, mtime, size) of a file ("npz", "d4rl") or Minari dataset ("minari");
    `shown` is the name the messages use."""
    del resolved, mtime_ns, size  # the cache key
    from rpl_jax import play_data

    if kind == "minari":
        return play_data.load_minari(shown)
    if kind == "d4rl":
        return play_data.load_d4rl_hdf5(shown)
    return play_data.load_play_data(shown)


def check_dataset(flag: str, dataset: str | Path) -> None:
    """`read_dataset` for a driver's checks: any problem with the dataset as one ValueError naming `flag`."""
    try:
        read_dataset(dataset)
    except (ValueError, FileNotFoundError) as err:
        raise type(err)(f"{flag} {err}" if str(err).startswith("dataset ") else f"{flag}: {err}") from None


def play_data_version(data) -> str:
    """A short identifier of a dataset's contents (generator, seed, N, and a digest of the arrays)."""
    digest = hashlib.sha256()
    for arr in (data.states, data.actions, data.lengths):
        digest.update(np.ascontiguousarray(arr).tobytes())
    return f"{data.generator}-seed{data.seed}-n{data.num}-{digest.hexdigest()[:10]}"


class PlayDataMismatch(ValueError):
    """A saved policy's play data cannot be rebuilt here (found once the data are read, in a driver's main): the
    CLIs print it as one line, like a validation error, before anything is evaluated or written."""


def goal_states_meta(goal_names: list[tuple[str, ...]], goals: KR.Goal, only: int | None = None) -> dict:
    """The "goal_states" entry of a saved policy's meta: each goal's policy-facing state [S], by goal name, so that
    evaluating it later needs no play data (its goal states came from the demos, which are not the same on every
    processor: BENCHMARKS.md, "Play data"). `only`: goal k alone (a policy fine-tuned for that goal)."""
    states = np.asarray(goals.state, np.float32)  # [K, S]
    keep = range(len(goal_names)) if only is None else [only]
    return {"goal_states": {",".join(goal_names[k]): states[k].tolist() for k in keep}}


def stores_goal_states(meta: dict, goal_names: list[tuple[str, ...]]) -> bool:
    """Whether a saved policy's meta has the goal state of every goal in `goal_names` (`goal_states_meta`)."""
    stored = meta.get("goal_states") or {}
    return all(",".join(names) in stored for names in goal_names)


def policy_goals(meta: dict, goal_names: list[tuple[str, ...]], data: DataConfig, allow_other_data: bool = False,
                 log=print) -> tuple[KR.Goal, str]:
    """[K] goals a saved policy is evaluated toward, and where their states came from.

    The states the policy trained toward where its meta stores them (`goal_states_meta`) for every goal asked;
    else made from the play data (`make_goals`, generated or read as the run did), which must be the data the
    policy trained on (meta "data_version"): other demos give it another goal input than in training, so that is
    `PlayDataMismatch` unless `allow_other_data` (then one log line says so).
    """
    if stores_goal_states(meta, goal_names):
        stored = meta["goal_states"]
        goals = KR.stack_goals([KR.make_goal(names).replace(state=jnp.asarray(stored[",".join(names)], jnp.float32))
                                for names in goal_names])
        return goals, "the checkpoint's goal states"
    play, source = load_or_generate_play_data(data.dataset or None, data.num_demos, data.data_seed, data.cache_dir,
                                              physics=data.physics, scene=data.scene)
    trained_on, version = meta.get("data_version"), play_data_version(play)
    if trained_on and trained_on != version:
        if not allow_other_data:
            raise PlayDataMismatch(
                f"the play data ({source}: {version}) is not the policy's ({trained_on}), whose goal states came from "
                "its demos: pass --dataset with that file, or --allow-other-data to evaluate toward this data's goal "
                "states (another goal input than in training)")
        log(f"goal states from {version}, not the policy's play data {trained_on} (--allow-other-data)")
    return make_goals(goal_names, play, data.goal_state, log=log), f"{source} ({version})"


def load_relay_data(data_config: DataConfig, capacity: int = 0, horizon: int | None = None, log=print):
    """(RelayData on device, PlayData, data version string) for a DataConfig."""
    play, source = load_or_generate_play_data(
        data_config.dataset or None, data_config.num_demos, data_config.data_seed, data_config.cache_dir, log=log,
        physics=data_config.physics, scene=data_config.scene)
    relay = make_relay_data(play.states, play.actions, play.lengths, w_low=data_config.w_low,
                            w_high=data_config.w_high, capacity=capacity, horizon=horizon)
    return relay, play, play_data_version(play), source


def make_goals(goal_names: list[tuple[str, ...]], play, goal_state: str = "play", log=print) -> KR.Goal:
    """[K] stacked `Goal`s for the policies: `DataConfig.goal_state` "play" (`kitchen_rules.play_goal` on the play data,
    falling back to `kitchen_rules.make_goal` for a compound goal that no demo did, with one log line) or "init"."""
    out = []
    for names in goal_names:
        goal = KR.play_goal(names, play.states, play.lengths, play.sequences) if goal_state == "play" else None
        if goal is None and goal_state == "play":
            log(f"goal {','.join(names)}: no play demo did it; its goal state is the initial state with the "
                "elements at their targets")
        out.append(KR.make_goal(names) if goal is None else goal)
    return KR.stack_goals(out)
