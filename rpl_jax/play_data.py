"""Play data: unstructured demonstrations (paper Section 4.2/5) as padded numpy arrays, and its file formats.

`PlayData` holds N demos padded to a common length T: states [N, T, S] (the 30-D observed state *before* each
action), actions [N, T, A], lengths [N] (valid steps; entries past a demo's length are the last state repeated and
zero actions), the sequence of four element names each demo manipulates, the generator version and seed.

Formats:
  * our own .npz (`save_play_data` / `load_play_data`), with a format-version key;
  * D4RL kitchen HDF5 (datasets "observations" [T, 60] whose first 30 columns are the state, "actions" [T, 9],
    "terminals"/"timeouts" marking each episode's last step);
  * Minari datasets (`load_minari` / `save_minari`, with the `minari` package): named "minari:ID" (a local
    dataset id) or by their folder; FrankaKitchen-v1's observation dict (the D4RL/kitchen datasets, and ours).
Malformed or mis-shaped inputs raise ValueError naming the problem; nothing is reshaped silently.
"""

from __future__ import annotations

import dataclasses
import os
import re
import shutil
import tempfile
import warnings
import zipfile
import zlib
from pathlib import Path

import numpy as np

from rpl_jax import kitchen_rules as KR
from rpl_jax.files import atomic_open

FORMAT_VERSION = 1
_KEYS = ("format_version", "states", "actions", "lengths", "sequences", "generator", "seed")


@dataclasses.dataclass(frozen=True)
class PlayData:
    """N padded demos.

    Attributes:
      states: [N, T, S] float32 observed state before each action.
      actions: [N, T, A] float32 actions in [-1, 1].
      lengths: [N] int32 valid steps per demo.
      sequences: N tuples of element names (four for scripted play; () when unknown, e.g. D4RL).
      generator: version string of what produced the data.
      seed: seed of the generator (-1 when not applicable).
    """

    states: np.ndarray
    actions: np.ndarray
    lengths: np.ndarray
    sequences: tuple
    generator: str
    seed: int

    def __post_init__(self):
        validate(self)

    @property
    def num(self) -> int:
        return int(self.states.shape[0])

    def valid_mask(self) -> np.ndarray:
        """[N, T] float32 1 where a step is inside its demo."""
        return (np.arange(self.states.shape[1])[None] < self.lengths[:, None]).astype(np.float32)


def validate(data: PlayData) -> None:
    """Raise ValueError naming the first inconsistency in shapes, dtypes or contents."""
    s, a, n = np.asarray(data.states), np.asarray(data.actions), np.asarray(data.lengths)
    if s.ndim != 3 or s.shape[-1] != KR.STATE_SIZE:
        raise ValueError(f"states must be [N, T, {KR.STATE_SIZE}], got shape {s.shape}")
    if a.ndim != 3 or a.shape[-1] != KR.ACTION_SIZE:
        raise ValueError(f"actions must be [N, T, {KR.ACTION_SIZE}], got shape {a.shape}")
    if a.shape[:2] != s.shape[:2]:
        raise ValueError(f"actions {a.shape[:2]} and states {s.shape[:2]} disagree on [N, T]")
    if n.shape != (s.shape[0],):
        raise ValueError(f"lengths must be [N] = [{s.shape[0]}], got shape {n.shape}")
    if n.size and (n.min() < 1 or n.max() > s.shape[1]):
        raise ValueError(f"lengths must lie in [1, T={s.shape[1]}], got min {n.min()} max {n.max()}")
    if len(data.sequences) != s.shape[0]:
        raise ValueError(f"sequences has {len(data.sequences)} entries for {s.shape[0]} demos")
    for seq in data.sequences:
        for name in seq:
            if name not in KR.ELEMENTS:
                raise ValueError(f"unknown element {name!r} in sequence {seq}")
    if not (np.isfinite(s).all() and np.isfinite(a).all()):
        raise ValueError("states/actions contain NaN or inf")


def make_play_data(states: list[np.ndarray], actions: list[np.ndarray], sequences: list[tuple],
                   generator: str, seed: int, horizon: int | None = None) -> PlayData:
    """Pad variable-length demos ([T_i, S] states, [T_i, A] actions) into a PlayData of length max T_i or horizon."""
    if len(states) != len(actions):
        raise ValueError(f"{len(states)} state arrays but {len(actions)} action arrays")
    lengths = np.array([len(x) for x in states], np.int32)
    for i, (x, u) in enumerate(zip(states, actions)):
        if len(x) != len(u):
            raise ValueError(f"demo {i}: {len(x)} states but {len(u)} actions")
    t = int(horizon if horizon is not None else (lengths.max() if len(lengths) else 1))
    if len(lengths) and lengths.max() > t:
        raise ValueError(f"a demo has {lengths.max()} steps, more than the horizon {t}")
    n = len(states)
    s_out = np.zeros((n, t, KR.STATE_SIZE), np.float32)
    a_out = np.zeros((n, t, KR.ACTION_SIZE), np.float32)
    for i, (x, u) in enumerate(zip(states, actions)):
        x, u = np.asarray(x, np.float32), np.asarray(u, np.float32)
        if x.ndim != 2 or x.shape[1] != KR.STATE_SIZE or u.ndim != 2 or u.shape[1] != KR.ACTION_SIZE:
            raise ValueError(f"demo {i}: states {x.shape} / actions {u.shape}, expected [T, 30] / [T, 9]")
        s_out[i, :len(x)], s_out[i, len(x):] = x, x[-1]
        a_out[i, :len(u)] = u
    return PlayData(states=s_out, actions=a_out, lengths=lengths, sequences=tuple(tuple(q) for q in sequences),
                    generator=generator, seed=int(seed))


def save_play_data(path: str | Path, data: PlayData) -> None:
    """Write one compressed .npz file (arrays plus version, generator, seed and sequences), creating missing
    parent folders. The file is written beside `path` and renamed over it, so an interrupted save never leaves a
    truncated file or destroys the one already there."""
    validate(data)
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{path}: is a folder; give a file path such as {path / 'play_data.npz'}")
    seqs = np.array(["|".join(q) for q in data.sequences], dtype=np.str_)
    # A file object, not a name: np.savez would append ".npz" to a name that lacks it.
    with atomic_open(path) as f:
        # Compressed: most object coordinates sit still for most of a demo (400 demos: ~17 MB raw).
        np.savez_compressed(f, format_version=np.int32(FORMAT_VERSION), states=data.states.astype(np.float32),
                            actions=data.actions.astype(np.float32), lengths=data.lengths.astype(np.int32),
                            sequences=seqs, generator=np.str_(data.generator), seed=np.int64(data.seed))


def _brief(err: BaseException) -> str:
    """An exception as one short line (library messages can span lines)."""
    return " ".join(f"{type(err).__name__}: {err}".split())[:200]


_NPZ_EXPECTED = f"expected a play-data .npz of rpl_jax.play_data.save_play_data (arrays {', '.join(_KEYS)})"
# What numpy, zipfile and zlib raise on a file that is not a readable .npz (random bytes, truncated, not a zip).
_READ_ERRORS = (OSError, ValueError, EOFError, KeyError, TypeError, zipfile.BadZipFile, zlib.error)


def load_play_data(path: str | Path) -> PlayData:
    """Read a file written by `save_play_data`. Every unreadable or malformed file (not a zip of arrays, truncated,
    missing keys, unknown version, bad shapes or values) raises one ValueError naming the file and what was
    expected, so that a driver can report it in one line before it creates anything."""
    try:
        with open(path, "rb") as raw:
            head = raw.read(6)
        if not head.startswith((b"PK", b"\x93NUMPY")):  # numpy would blame pickles and suggest allow_pickle
            why = "an empty file" if not head else "not a zip archive"
            raise ValueError(f"{path}: not a play-data .npz file ({why}); {_NPZ_EXPECTED}")
        f = np.load(path, allow_pickle=False)
    except _READ_ERRORS as err:
        if str(err).startswith(f"{path}: "):
            raise
        raise ValueError(f"{path}: not a play-data .npz file ({_brief(err)}); {_NPZ_EXPECTED}") from err
    if not isinstance(f, np.lib.npyio.NpzFile):
        raise ValueError(f"{path}: a single .npy array, not a play-data .npz; {_NPZ_EXPECTED}")
    with f:
        missing = [k for k in _KEYS if k not in f.files]
        if missing:
            raise ValueError(f"{path}: play-data file lacks keys {missing}; {_NPZ_EXPECTED}")
        try:
            version = int(f["format_version"])
            arrays = {k: f[k] for k in ("states", "actions", "lengths", "sequences", "generator", "seed")}
        except _READ_ERRORS as err:  # a member truncated or corrupt inside an intact zip directory
            raise ValueError(f"{path}: unreadable play-data .npz ({_brief(err)}); {_NPZ_EXPECTED}") from err
    if version != FORMAT_VERSION:
        raise ValueError(f"{path}: play-data format version {version}, this code reads {FORMAT_VERSION}")
    try:
        seqs = tuple(tuple(x for x in str(q).split("|") if x) for q in np.atleast_1d(arrays["sequences"]))
        return PlayData(states=arrays["states"].astype(np.float32), actions=arrays["actions"].astype(np.float32),
                        lengths=arrays["lengths"].astype(np.int32), sequences=seqs,
                        generator=str(arrays["generator"]), seed=int(arrays["seed"]))
    except (ValueError, TypeError) as err:  # validate()'s message, or a key of the wrong kind
        raise ValueError(f"{path}: malformed play data: {_brief(err) if isinstance(err, TypeError) else err}") \
            from err


def _split_episodes(obs: np.ndarray, actions: np.ndarray, ends: np.ndarray, source: str,
                    generator: str) -> PlayData:
    if obs.ndim != 2 or obs.shape[1] < KR.STATE_SIZE:
        raise ValueError(f"{source}: observations must be [T, >=30] (first 30 columns the state), got {obs.shape}")
    if actions.ndim != 2 or actions.shape[1] != KR.ACTION_SIZE:
        raise ValueError(f"{source}: actions must be [T, {KR.ACTION_SIZE}], got {actions.shape}")
    if len(actions) != len(obs) or len(ends) != len(obs):
        raise ValueError(f"{source}: observations ({len(obs)}), actions ({len(actions)}) and "
                         f"terminals/timeouts ({len(ends)}) differ in length")
    if len(obs) == 0:
        raise ValueError(f"{source}: empty dataset")
    ends = ends.astype(bool).copy()
    ends[-1] = True
    cut = np.flatnonzero(ends) + 1
    starts = np.concatenate([[0], cut[:-1]])
    states = [obs[a:b, :KR.STATE_SIZE] for a, b in zip(starts, cut)]
    acts = [actions[a:b] for a, b in zip(starts, cut)]
    return make_play_data(states, acts, [()] * len(states), generator=generator, seed=-1)


def load_d4rl_hdf5(path: str | Path) -> PlayData:
    """D4RL kitchen HDF5 ("observations" [T, 60], "actions" [T, 9], "terminals"/"timeouts" [T]) -> PlayData.

    Episodes end where terminals or timeouts is set (and at the last step); sequences are unknown (()).
    """
    try:
        import h5py
    except ImportError as err:
        raise ValueError(f"{path}: reading a D4RL .hdf5 needs the h5py package (pip install h5py)") from err

    expected = ("expected a D4RL kitchen HDF5 with datasets 'observations' [T, >=30], 'actions' [T, 9] and "
                "'terminals' and/or 'timeouts' [T]")
    try:
        f = h5py.File(path, "r")
    except OSError as err:
        raise ValueError(f"{path}: not an HDF5 file ({_brief(err)}); {expected}") from err
    with f:
        for key in ("observations", "actions"):
            if key not in f:
                raise ValueError(f"{path}: D4RL file lacks dataset {key!r} (has {sorted(f.keys())}); {expected}")
        if "terminals" not in f and "timeouts" not in f:
            raise ValueError(f"{path}: D4RL file has neither 'terminals' nor 'timeouts' to split episodes")
        try:
            obs, actions = np.asarray(f["observations"]), np.asarray(f["actions"])
            flags = {key: np.asarray(f[key]) for key in ("terminals", "timeouts") if key in f}
        except (OSError, ValueError, KeyError, TypeError) as err:  # corrupt chunks, or a group where data belongs
            raise ValueError(f"{path}: unreadable D4RL HDF5 ({_brief(err)}); {expected}") from err
    if obs.ndim != 2:
        raise ValueError(f"{path}: observations must be [T, >=30] (first 30 columns the state), got {obs.shape}")
    ends = np.zeros(len(obs), bool)
    for key, flag in flags.items():
        if flag.shape != (len(obs),):
            raise ValueError(f"{path}: {key} must be [T] = [{len(obs)}], got {flag.shape}")
        ends |= flag.astype(bool)
    try:
        return _split_episodes(obs, actions, ends, str(path), generator="d4rl")
    except ValueError as err:
        msg = str(err)
        raise ValueError(msg if msg.startswith(str(path)) else f"{path}: malformed play data: {msg}") from err


# ------------------------------------------------------------------------------------------------ Minari

MINARI_PREFIX = "minari:"  # how --data.dataset names a local Minari dataset by its id
MINARI_ID = "rpl_jax/kitchen-play-v0"  # the id `experiments.make_play_data --format minari` writes by default
CONTROL_DT = 0.08  # seconds per action (FrankaKitchen-v1's 40 x 0.002 s, the edited kitchen's 10 x 0.008 s)
OBS_SIZE = 59  # FrankaKitchen-v1's "observation": robot qpos 9, robot qvel 9, object qpos 21, object qvel 20
_KETTLE = 23  # first state column of the kettle's free joint (position 3, quaternion w x y z 4)
# A dataset id as minari's parse_dataset_id reads one, with the version it requires: (namespace/)name-vN.
_MINARI_ID_RE = re.compile(r"(?:[-_\w][-_\w/]*[-_\w]+/)?[-_\w]+?-v\d+")
_MINARI_EXPECTED = (f"expected {MINARI_PREFIX}ID with ID a local Minari dataset id (namespace/)name-vN, e.g. "
                    f"{MINARI_PREFIX}{MINARI_ID} or {MINARI_PREFIX}D4RL/kitchen/mixed-v2, or the path of a Minari "
                    "dataset folder (the one holding data/metadata.json)")


def minari_root() -> Path:
    """Where Minari keeps local datasets: $MINARI_DATASETS_PATH, else ~/.minari/datasets (minari's own
    `get_dataset_path` also creates it; this does not)."""
    env = os.environ.get("MINARI_DATASETS_PATH")
    return Path(env) if env is not None else Path.home() / ".minari" / "datasets"


def is_minari_id(text: str) -> bool:
    """Whether `text` is a well-formed Minari dataset id, (namespace/)name-vN."""
    return _MINARI_ID_RE.fullmatch(text) is not None


def is_minari_name(dataset: str | Path) -> bool:
    """Whether `dataset` names a Minari dataset: "minari:ID", or a folder holding data/metadata.json (or
    metadata.json itself, a dataset's data/ folder)."""
    if str(dataset).startswith(MINARI_PREFIX):
        return True
    path = Path(dataset)
    return (path / "data" / "metadata.json").is_file() or (path / "metadata.json").is_file()


def local_minari_ids(root: Path | None = None, limit: int = 8) -> list[str]:
    """Ids of the datasets under `root` (default `minari_root()`), sorted, at most `limit` of them."""
    root = minari_root() if root is None else Path(root)
    found = []
    if root.is_dir():
        for meta in sorted(root.glob("**/data/metadata.json")):
            rel = meta.parent.parent.relative_to(root)
            if not any(part.startswith(".") for part in rel.parts):
                found.append(rel.as_posix())
    return found[:limit]


def minari_data_path(dataset: str | Path) -> Path:
    """The data folder of a Minari dataset named as --data.dataset names one: "minari:ID" (ID a dataset under
    `minari_root()`) or the path of a dataset's folder (the one holding data/, or data/ itself). A malformed id
    or a folder that is not a dataset raises ValueError, a well-formed id that is not there FileNotFoundError, each
    naming what was expected; nothing is created."""
    text = str(dataset)
    if text.startswith(MINARI_PREFIX):
        dataset_id = text[len(MINARI_PREFIX):]
        if not is_minari_id(dataset_id):
            raise ValueError(f"{text}: not a Minari dataset id; {_MINARI_EXPECTED}")
        root = minari_root()
        data = root / dataset_id / "data"
        if not (data / "metadata.json").is_file():
            known = local_minari_ids(root)
            where = "$MINARI_DATASETS_PATH" if "MINARI_DATASETS_PATH" in os.environ else "the default folder"
            raise FileNotFoundError(
                f"{text}: no Minari dataset {dataset_id} under {root} ({where}; local datasets there: "
                f"{', '.join(known) if known else 'none'}); get one with `minari download {dataset_id}` or write "
                f"our play data as one with `python -m experiments.make_play_data --format minari --out "
                f"{dataset_id}`")
        return data
    path = Path(dataset)
    for data in (path / "data", path):
        if (data / "metadata.json").is_file():
            return data
    raise ValueError(f"{path}: not a Minari dataset folder (no data/metadata.json in it); {_MINARI_EXPECTED}")


def _import_minari(shown: str):
    try:
        import minari
    except ImportError as err:
        raise ValueError(f"{shown}: reading or writing Minari datasets needs the minari package (pip install "
                         "'rpl_jax[minari]'); D4RL kitchen .hdf5 files read without it") from err
    return minari


def _minari_states(obs, shown: str, i: int) -> np.ndarray:
    """One episode's observations [T + 1, ...] -> states [T + 1, 30]: FrankaKitchen-v1's dict (or a flat [T + 1,
    59] array) by its qpos columns, any other flat array of >= 30 columns by its first 30 (D4RL's layout)."""
    if isinstance(obs, dict):
        if "observation" not in obs:
            raise ValueError(f"{shown}: episode {i}'s observations are a dict without 'observation' (keys "
                             f"{sorted(obs)}); expected FrankaKitchen-v1's observation dict")
        obs = obs["observation"]
    obs = np.asarray(obs)
    if obs.ndim != 2 or obs.shape[1] < KR.STATE_SIZE:
        raise ValueError(f"{shown}: episode {i}'s observations must be [T+1, 59] (FrankaKitchen-v1) or [T+1, >=30] "
                         f"(first 30 columns the state), got {obs.shape}")
    if obs.shape[1] == OBS_SIZE:
        return np.concatenate([obs[:, :9], obs[:, 18:39]], axis=1)
    return obs[:, :KR.STATE_SIZE]


def load_minari(dataset: str | Path) -> PlayData:
    """A Minari kitchen dataset ("minari:ID" or a dataset folder, see `minari_data_path`) -> PlayData.

    The state of each step is the qpos part of its observation (FrankaKitchen-v1's 59-D "observation": columns
    0-8 and 18-38; a flat observation of another width: its first 30 columns); Minari's last observation of an
    episode (after its last action) is dropped. Sequences come from the episodes' "tasks_to_complete" metadata
    (written by `save_minari`; () without it), generator and seed from the dataset's rpl_jax metadata (else
    "minari:<dataset id>" and -1). Requires the minari package; any problem raises one ValueError naming the
    dataset and what was expected (FileNotFoundError for an id that is not there)."""
    data_path = minari_data_path(dataset)
    shown = str(dataset)
    minari = _import_minari(shown)
    expected = "expected a Minari dataset (data/metadata.json and its episodes) of the kitchen: actions [T, 9]"
    try:
        ds = minari.MinariDataset(data_path)
        meta = ds.storage.metadata
        episode_meta = list(ds.storage.get_episode_metadata(ds.episode_indices))
        episodes = list(ds.iterate_episodes())
    except Exception as err:  # json, h5py, pyarrow, space deserialisation, minari's asserts
        raise ValueError(f"{shown}: unreadable Minari dataset ({_brief(err)}); {expected}") from err
    if not episodes:
        raise ValueError(f"{shown}: the Minari dataset has no episodes")
    states, acts, seqs = [], [], []
    for i, (ep, em) in enumerate(zip(episodes, episode_meta)):
        s = _minari_states(ep.observations, shown, i)
        a = np.asarray(ep.actions)
        if a.ndim != 2 or a.shape[1] != KR.ACTION_SIZE:
            raise ValueError(f"{shown}: episode {i}'s actions must be [T, {KR.ACTION_SIZE}], got {a.shape}")
        if len(a) == 0 or len(s) != len(a) + 1:
            raise ValueError(f"{shown}: episode {i} has {len(s)} observations for {len(a)} actions; expected T + 1 "
                             "for T >= 1")
        states.append(s[:-1].astype(np.float32))
        acts.append(a.astype(np.float32))
        tasks = em.get("tasks_to_complete", "")
        seqs.append(tuple(x for x in str(tasks).split("|") if x))
    generator = meta.get("rpl_jax_generator") or f"minari:{meta.get('dataset_id', shown)}"
    try:
        return make_play_data(states, acts, seqs, generator=str(generator), seed=int(meta.get("rpl_jax_seed", -1)))
    except (ValueError, TypeError) as err:
        raise ValueError(f"{shown}: malformed play data: {err}") from err


def minari_spaces():
    """(observation space, action space) of FrankaKitchen-v1 with all seven tasks, as `rpl_jax.gym_env`'s env
    has them: {"observation": Box(59), "achieved_goal"/"desired_goal": {task: Box(k)}}, actions Box(-1, 1, (9,))."""
    from gymnasium import spaces

    goal_space = spaces.Dict({t: spaces.Box(-np.inf, np.inf, shape=(len(KR.ELEMENT_INDICES[t]),), dtype="float64")
                              for t in KR.ELEMENTS})
    obs_space = spaces.Dict({"desired_goal": goal_space, "achieved_goal": goal_space,
                             "observation": spaces.Box(-np.inf, np.inf, shape=(OBS_SIZE,), dtype="float64")})
    return obs_space, spaces.Box(low=-1.0, high=1.0, shape=(KR.ACTION_SIZE,), dtype=np.float64)


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)


def state_velocities(states: np.ndarray, dt: float = CONTROL_DT) -> np.ndarray:
    """[T, 30] states -> [T, 29] velocity estimates in MuJoCo's qvel layout: backward differences over one
    control step (the first step's are 0); the kettle's free joint gets its linear velocity and its angular
    velocity in the body frame (MuJoCo's `mj_differentiatePos`), from the normalised quaternions."""
    q = np.asarray(states, np.float64)
    v = np.zeros((len(q), 29))
    if len(q) < 2:
        return v
    v[1:, :_KETTLE + 3] = (q[1:, :_KETTLE + 3] - q[:-1, :_KETTLE + 3]) / dt
    quat = q[:, _KETTLE + 3:_KETTLE + 7]
    quat = quat / np.maximum(np.linalg.norm(quat, axis=-1, keepdims=True), 1e-12)
    rel = _quat_mul(quat[:-1] * np.array([1.0, -1.0, -1.0, -1.0]), quat[1:])  # q_prev^-1 q_next
    rel *= np.where(rel[:, :1] < 0, -1.0, 1.0)  # the short way round
    sin = np.linalg.norm(rel[:, 1:], axis=-1)
    angle = 2.0 * np.arctan2(sin, rel[:, 0])
    scale = np.where(sin > 1e-12, angle / np.maximum(sin, 1e-12), 2.0)
    v[1:, _KETTLE + 3:] = rel[:, 1:] * scale[:, None] / dt
    return v


def minari_observations(states: np.ndarray) -> dict:
    """[T, 30] observed states -> FrankaKitchen-v1's observation dict of T + 1 steps: "observation" [T + 1, 59]
    (the recorded positions, velocities from `state_velocities`), "achieved_goal" {task: [T + 1, k]} (each task's
    recorded qpos), "desired_goal" {task: [T + 1, k]} (its target). Play data keeps the state before each action,
    not the one after the last, so the last observation repeats the one before it."""
    q = np.asarray(states, np.float64)
    v = state_velocities(q)
    obs = np.concatenate([q[:, :9], v[:, :9], q[:, 9:], v[:, 9:]], axis=1)
    obs = np.concatenate([obs, obs[-1:]], axis=0)
    q = np.concatenate([q, q[-1:]], axis=0)
    return {"observation": obs,
            "achieved_goal": {t: q[:, list(KR.ELEMENT_INDICES[t])] for t in KR.ELEMENTS},
            "desired_goal": {t: np.broadcast_to(np.asarray(KR.ELEMENT_GOALS[t], np.float64),
                                                (len(q), len(KR.ELEMENT_GOALS[t]))).copy() for t in KR.ELEMENTS}}


def minari_rewards(states: np.ndarray, sequence: tuple) -> np.ndarray:
    """[T] FrankaKitchen-v1's reward with tasks_to_complete = `sequence`: the tasks of it first within
    `kitchen_rules.BONUS_THRESH` of their targets in the state after each action (each counts once), judged on the
    recorded states (the last action's on the last state)."""
    q = np.asarray(states, np.float64)
    after = np.concatenate([q[1:], q[-1:]], axis=0)
    rewards = np.zeros(len(q))
    for task in sequence:
        dist = np.linalg.norm(after[:, list(KR.ELEMENT_INDICES[task])] - np.asarray(KR.ELEMENT_GOALS[task]), axis=-1)
        hits = np.flatnonzero(dist < KR.BONUS_THRESH)
        if hits.size:
            rewards[hits[0]] += 1.0
    return rewards


def save_minari(dataset_id: str, data: PlayData, description: str | None = None) -> Path:
    """Write `data` as a Minari dataset `dataset_id` under `minari_root()` (minari's own
    `create_dataset_from_buffers`; HDF5) and return its folder.

    Each demo is an episode of its valid steps: observations in FrankaKitchen-v1's dict layout
    (`minari_observations`), the actions, FrankaKitchen-v1's rewards (`minari_rewards`), no termination (play
    goes on a few steps past its last task) and truncation at the last step, infos "tasks_completed" (how many of
    the demo's tasks are done at each observation); episode metadata "tasks_to_complete"
    (the demo's sequence, "|"-joined); dataset metadata naming the generator ("algorithm_name",
    "rpl_jax_generator", "rpl_jax_seed"). Written in a hidden folder beside it and renamed into place, so a
    reader never sees half a dataset. Raises ValueError for a malformed or existing id."""
    shown = f"{MINARI_PREFIX}{dataset_id}"
    if not is_minari_id(dataset_id):
        raise ValueError(f"{dataset_id}: not a Minari dataset id; expected (namespace/)name-vN, e.g. {MINARI_ID}")
    root = minari_root()
    final = root / dataset_id
    if final.exists():
        raise ValueError(f"{shown}: {final} already exists (Minari datasets are not overwritten); choose another id "
                         "or version, or remove it with `minari delete ID`")
    minari = _import_minari(shown)
    from minari.data_collector import EpisodeBuffer

    validate(data)
    buffers = []
    for i in range(data.num):
        n = int(data.lengths[i])
        s = data.states[i, :n]
        truncations = np.zeros(n, bool)
        truncations[-1] = True
        rewards = minari_rewards(s, data.sequences[i])
        done = np.concatenate([[0], np.cumsum(rewards)]).astype(np.int64)  # at each of the T + 1 observations
        buffers.append(EpisodeBuffer(id=i, observations=minari_observations(s),
                                     actions=data.actions[i, :n].astype(np.float64), rewards=rewards,
                                     terminations=np.zeros(n, bool), truncations=truncations,
                                     infos={"tasks_completed": done}))
    obs_space, act_space = minari_spaces()
    root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".rpl_jax-", dir=root))  # hidden: minari's listings skip it
    old = os.environ.get("MINARI_DATASETS_PATH")
    try:
        os.environ["MINARI_DATASETS_PATH"] = str(tmp)
        with warnings.catch_warnings():  # minari warns of each metadata field left out (env spec, permalink...)
            warnings.simplefilter("ignore", UserWarning)
            ds = minari.create_dataset_from_buffers(
                dataset_id, buffers, observation_space=obs_space, action_space=act_space,
                algorithm_name=data.generator, author="rpl_jax", data_format="hdf5",
                description=description or (
                    f"rpl_jax play data ({data.generator}, seed {data.seed}, {data.num} demos) in "
                    "FrankaKitchen-v1's observation layout; velocities are backward differences of the recorded "
                    "positions, each episode's last observation repeats the one before it."))
        ds.storage.update_metadata({"rpl_jax_generator": data.generator, "rpl_jax_seed": int(data.seed),
                                    "rpl_jax_format_version": FORMAT_VERSION})
        ds.storage.update_episode_metadata([{"tasks_to_complete": "|".join(q)} for q in data.sequences])
        final.parent.mkdir(parents=True, exist_ok=True)
        for ns in Path(dataset_id).parents:  # minari's namespace metadata, where the real root lacks it
            src = tmp / ns / "namespace_metadata.json"
            if ns != Path(".") and src.is_file() and not (root / ns / "namespace_metadata.json").exists():
                (root / ns).mkdir(parents=True, exist_ok=True)
                shutil.copy2(src, root / ns / "namespace_metadata.json")
        os.rename(tmp / dataset_id, final)
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old
        shutil.rmtree(tmp, ignore_errors=True)
    return final
