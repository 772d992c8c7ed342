"""Configs as JSON: dataclasses to plain JSON and back (a run's stored config), their stable hash (cache keys, run
fingerprints), and the fields added after runs existed, which a fingerprint leaves out at their old value so that
an older run still resumes.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np


def to_jsonable(obj: Any) -> Any:
    """Dataclasses, numpy/jax scalars and arrays, tuples and paths -> plain JSON types."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, (np.ndarray, jax.Array)):
        arr = np.asarray(obj)
        return arr.item() if arr.ndim == 0 else arr.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def from_jsonable(cls: type, stored: Mapping[str, Any]) -> Any:
    """A frozen config dataclass rebuilt from its `to_jsonable` form (a run's stored config): nested configs
    rebuilt in turn, lists back to tuples where the field's default is one; fields `cls` no longer has are
    dropped and fields the stored form lacks (added after it was written) keep their defaults."""
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in stored:
            continue
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
        value = stored[f.name]
        if dataclasses.is_dataclass(default) and isinstance(value, Mapping):
            value = from_jsonable(type(default), value)
        elif isinstance(default, tuple) and isinstance(value, list):
            value = tuple(tuple(v) if isinstance(v, list) else v for v in value)
        kwargs[f.name] = value
    return cls(**kwargs)


def config_hash(*objs: Any, length: int = 12) -> str:
    """A short stable hash of configs (dataclasses or JSON-able values), for cache keys."""
    text = json.dumps([to_jsonable(o) for o in objs], sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:length]


# Config fields added after runs with --resume existed, with the value that reproduces the older behaviour. A
# fingerprint leaves such a field out while it has that value, so an older run keeps its fingerprint and resumes.
ADDED_FIELDS: dict[str, Any] = {
    "env.reset_noise": 0.0, "rrf.high_rollout": "sample", "flat_log_std": None,
    # The engines and the stock scene (before them: the edited scene on MJX's JAX engine, no Warp buffers).
    "data.scene": "edited", "env.model.scene": "edited", "env.model.engine": "auto", "env.model.max_worlds": 2048,
    "env.model.contacts_per_world": 64, "env.model.constraints_per_world": 512, "env.model.warp_graph_mode": "warp",
    # A goal-conditioned low level (a distillation student's option).
    "policy.low_sees_goal": False, "distill.goal_input": False,
    # Contacts of the arm's links that cannot touch, excluded (the same physics, a cheaper stock-scene step).
    "env.model.exclude_untouchable_links": False,
    # A wall-clock limit on one invocation (a volatile setting; left out at its default for the older hashes).
    "stop_after_seconds": 0.0, "final_stage_seconds": 0.0,
}


def without_added_defaults(fields: dict) -> dict:
    """`fields` (a config as JSON) without the `ADDED_FIELDS` entries that hold their old-behaviour value."""
    out = dict(fields)
    for dotted, old in ADDED_FIELDS.items():
        head, _, name = dotted.rpartition(".")
        parent = out
        for part in head.split(".") if head else []:
            if not isinstance(parent.get(part), dict):
                parent = None
                break
            parent[part] = dict(parent[part])  # copy on the way down: the caller's dict stays as it was
            parent = parent[part]
        if parent is not None and name in parent and parent[name] == old:
            del parent[name]
    return out
