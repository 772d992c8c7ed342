"""Play data: unstructured demonstrations (paper Section 4.2/5) as padded numpy arrays, and its file formats.

`PlayData` holds N demos padded to a common length T: states [N, T, S] (the 30-D observed state *before* each
action), actions [N, T, A], lengths [N] (valid steps; entries past a demo's length are the last state repeated and
zero actions), the sequence of four element names each demo manipulates, the generator version and seed.

Formats:
  * our own .npz (`save_play_data` / `load_play_data`), with a format-version key;
  * D4RL kitchen HDF5 (datasets "observations" [T, 60] whose first 30 columns are the state, "actions" [T, 9],
    "terminals"/"timeouts" marking each episode's last step);
  * Minari kitchen datasets (only when `minari` is importable).
Malformed or mis-shaped inputs raise ValueError naming the problem; nothing is reshaped silently.
"""

from __future__ import annotations

import dataclasses
import zipfile
import zlib
from pathlib import Path

import numpy as np

from rpl_jax import goals as G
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
    if s.ndim != 3 or s.shape[-1] != G.STATE_SIZE:
        raise ValueError(f"states must be [N, T, {G.STATE_SIZE}], got shape {s.shape}")
    if a.ndim != 3 or a.shape[-1] != G.ACTION_SIZE:
        raise ValueError(f"actions must be [N, T, {G.ACTION_SIZE}], got shape {a.shape}")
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
            if name not in G.ELEMENTS:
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
    s_out = np.zeros((n, t, G.STATE_SIZE), np.float32)
    a_out = np.zeros((n, t, G.ACTION_SIZE), np.float32)
    for i, (x, u) in enumerate(zip(states, actions)):
        x, u = np.asarray(x, np.float32), np.asarray(u, np.float32)
        if x.ndim != 2 or x.shape[1] != G.STATE_SIZE or u.ndim != 2 or u.shape[1] != G.ACTION_SIZE:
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
    if obs.ndim != 2 or obs.shape[1] < G.STATE_SIZE:
        raise ValueError(f"{source}: observations must be [T, >=30] (first 30 columns the state), got {obs.shape}")
    if actions.ndim != 2 or actions.shape[1] != G.ACTION_SIZE:
        raise ValueError(f"{source}: actions must be [T, {G.ACTION_SIZE}], got {actions.shape}")
    if len(actions) != len(obs) or len(ends) != len(obs):
        raise ValueError(f"{source}: observations ({len(obs)}), actions ({len(actions)}) and "
                         f"terminals/timeouts ({len(ends)}) differ in length")
    if len(obs) == 0:
        raise ValueError(f"{source}: empty dataset")
    ends = ends.astype(bool).copy()
    ends[-1] = True
    cut = np.flatnonzero(ends) + 1
    starts = np.concatenate([[0], cut[:-1]])
    states = [obs[a:b, :G.STATE_SIZE] for a, b in zip(starts, cut)]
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


def load_minari(dataset_id: str) -> PlayData:
    """A Minari kitchen dataset (e.g. "D4RL/kitchen/mixed-v2") -> PlayData; observations["observation"][:, :30]
    is the state. Requires the `minari` package and the dataset downloaded locally."""
    try:
        import minari
    except ImportError as err:
        raise ImportError("load_minari needs the 'minari' package (pip install minari) and the dataset "
                          "downloaded with `minari download <id>`; D4RL HDF5 files load with load_d4rl_hdf5") from err
    ds = minari.load_dataset(dataset_id)
    states, acts = [], []
    for ep in ds.iterate_episodes():
        obs = ep.observations["observation"] if isinstance(ep.observations, dict) else ep.observations
        obs = np.asarray(obs)
        if obs.ndim != 2 or obs.shape[1] < G.STATE_SIZE:
            raise ValueError(f"{dataset_id}: episode observations must be [T+1, >=30], got {obs.shape}")
        # Minari stores T+1 observations for T actions: the state before each action is obs[:-1].
        states.append(obs[:-1, :G.STATE_SIZE])
        acts.append(np.asarray(ep.actions))
    return make_play_data(states, acts, [()] * len(states), generator=f"minari:{dataset_id}", seed=-1)
