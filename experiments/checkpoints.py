"""The drivers' checkpoints: writing them, telling intact ones from damaged ones, and reading them back.

Layout (Brax's). A run's checkpoint directory holds `{step:012d}/` checkpoints written by orbax's
`CheckpointManager`; each has the items
  policy/      the policy pytree (`HierarchicalParams` or a flat `PolicyParams`), orbax StandardSave;
  meta/        JSON: {"kind": "hierarchical"|"flat", "policy_config": PolicyConfig fields, ...}, so that
               the checkpoint alone rebuilds the policy (`load_policy`);
  train_state/ optional: the whole training state (the driver's, PRNG key included) for `--resume`;
and, beside them, orbax's `_CHECKPOINT_METADATA` and `commit_success.txt` (its commit marker), and ours:
  SHA256SUMS   the SHA-256 of every other file of the checkpoint, in `sha256sum`'s format (so that
               `cd 000000000012 && sha256sum -c SHA256SUMS` checks one by hand), written once orbax has committed
               the checkpoint.

Orbax writes each checkpoint into a temporary directory and renames it only once all items are committed, so a
kill -9 at any moment leaves the previous checkpoints intact; an unfinished temporary directory
(`<step>.orbax-checkpoint-tmp*`) is never taken for a checkpoint, and is deleted when the next `Checkpointer` opens
the directory. `max_to_keep` keeps the last N.

Intact or damaged (`verify`). Orbax checks none of the bytes it reads back: a flipped byte in a data file restores
as a different number, without a word. A checkpoint with a SHA256SUMS is intact when every file listed there is
present with its digest and its meta JSON reads. One without (written before SHA256SUMS existed, or by a save
killed between orbax's commit and the SHA256SUMS after it) is checked by orbax alone: every item that
`_CHECKPOINT_METADATA` names is there, the meta JSON reads, and the policy and training state read whole
(tensorstore notices cut files and damaged indexes, not flipped bytes).

Every reader takes the newest intact checkpoint (`newest_intact`): `checkpoint_meta` (the drivers' checks before
a run), `Checkpointer.latest_step` and `restore_train_state` (--resume) and `load_policy` (evaluation,
distillation), so the check before a run and the restore pick the same one. A damaged checkpoint is reported in
one line naming it and the cause; a resume from an older one moves the damaged newer ones aside (into
`<directory>.damaged/`, for a look) so that the run can write its steps again. With none intact there is one
error line and nothing is touched.

A save that fails for the file system (disk full, a read-only or vanished directory: `CheckpointWriteError`) says
so in one line naming the step, the directory and the cause, after removing what it had written of that step (the
temporary directory, or the checkpoint without its SHA256SUMS); the checkpoints before it stay as they were.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import gc
import hashlib
import io
import json
import logging
import os
import re
import shutil
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from experiments.configs import from_jsonable, to_jsonable

from rpl_jax.networks import HierarchicalParams, PolicyConfig, PolicyParams, init_hierarchical, init_policy

_POLICY_KINDS = ("hierarchical", "flat")
ITEMS = ("policy", "meta", "train_state")
REQUIRED_ITEMS = ("policy", "meta")
CHECKSUMS = "SHA256SUMS"
META_FILE = "meta/metadata"  # where orbax's JsonSave puts the meta JSON
TMP_MARK = ".orbax-checkpoint-tmp"
_STEP_NAME = re.compile(r"[0-9]{12}")
# The causes of a failed write that are the file system's, not the program's: a save failing with one of these
# is reported in one line (CheckpointWriteError), anything else keeps its traceback.
_WRITE_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EFBIG, errno.EIO,
                 errno.ENOENT, errno.ENOTDIR, errno.EMFILE, errno.ENAMETOOLONG)


def _ocp():
    import orbax.checkpoint as ocp

    return ocp


def _say(line: str) -> None:
    """One line for the person running the driver (stderr: a warning, not a result)."""
    print(line, file=sys.stderr, flush=True)


@contextlib.contextmanager
def _quiet_orbax():
    """Orbax's own log lines off for a moment: reading a damaged or older checkpoint it logs warnings and errors
    ("Failed to json parse Metadata file", "Metadata file does not exist") that the one line here says better."""
    logger = logging.getLogger("absl")
    level = logger.level
    logger.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        logger.setLevel(level)


@contextlib.contextmanager
def _held_stderr(grace: float = 0.5):
    """Python's stderr held back for the block: passed on after it, or, when it raises, dropped once `grace`
    seconds have let the stragglers in. A save that fails mid-write (tensorstore's writes cut short) has orbax's
    threads print "Event loop is closed" tracebacks, tens of lines, for which the one line of
    CheckpointWriteError stands."""
    real, held, hook = sys.stderr, io.StringIO(), sys.unraisablehook
    sys.stderr = held
    sys.unraisablehook = sys.__unraisablehook__  # which prints to sys.stderr: those tracebacks are "unraisable"
    failed = False
    try:
        yield
    except BaseException:
        failed = True
        # The tasks whose errors orbax never collected log "Task exception was never retrieved" (asyncio's logger)
        # when they are garbage: now, not at the process's exit after the one line.
        asyncio_logger = logging.getLogger("asyncio")
        level = asyncio_logger.level
        asyncio_logger.setLevel(logging.CRITICAL)
        try:
            time.sleep(grace)
            gc.collect()
        finally:
            asyncio_logger.setLevel(level)
        raise
    finally:
        sys.stderr, sys.unraisablehook = real, hook
        if not failed and held.getvalue():
            real.write(held.getvalue())
            real.flush()


class _FailedSaveOrphans(logging.Filter):
    """Drops asyncio's "... exception was never retrieved" reports of the futures a failed save left behind (their
    errors name the checkpoint directory): the garbage collector finds some only at the process's exit, after the
    one line that said what failed. Other asyncio reports pass."""

    directories: set[str] = set()

    def filter(self, record: logging.LogRecord) -> bool:
        text = record.getMessage()
        if "never retrieved" not in text:
            return True
        if record.exc_info and record.exc_info[1] is not None:
            text += str(record.exc_info[1])
        return not any(d in text for d in self.directories)


_ORPHANS = _FailedSaveOrphans()


def _forget_orphans_of(directory: Path) -> None:
    _ORPHANS.directories.add(str(directory))
    logger = logging.getLogger("asyncio")
    if _ORPHANS not in logger.filters:
        logger.addFilter(_ORPHANS)


def _one_line(text: Any, limit: int = 300) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


# ------------------------------------------------------------------------------------------------ errors


class CheckpointError(Exception):
    """A checkpoint problem a driver reports in one line (`common.run_cli`: "error: ...", exit status 1)."""


class DamagedCheckpoint(CheckpointError, ValueError):
    """A checkpoint that is not intact: `path` and `cause` (one line, naming the damaged file or item)."""

    def __init__(self, path: Path, cause: str):
        super().__init__(f"checkpoint {path} is damaged: {cause}")
        self.path, self.cause = Path(path), cause


class NoIntactCheckpoint(CheckpointError, ValueError):
    """A directory of checkpoints none of which is intact; `damaged` lists them as (path, cause), newest first."""

    def __init__(self, directory: Path, damaged: list[tuple[Path, str]]):
        super().__init__(f"no intact checkpoint in {directory}: {describe_damaged(damaged)}")
        self.directory, self.damaged = Path(directory), damaged


class CheckpointWriteError(CheckpointError):
    """A save the file system refused (full, read-only, gone); the message names step, directory and cause."""


def describe_damaged(damaged: list[tuple[Path, str]]) -> str:
    """"000000000004 (cause); 000000000002 (cause)": the damaged checkpoints of a directory, for one line."""
    return "; ".join(f"{Path(p).name} ({cause})" for p, cause in damaged)


# ------------------------------------------------------------------------------------------- pytrees


def _is_key(x: Any) -> bool:
    return isinstance(x, jax.Array | jax.ShapeDtypeStruct) and jnp.issubdtype(x.dtype, jax.dtypes.prng_key)


def _keys_to_data(tree: Any) -> Any:
    """Typed PRNG keys -> their uint32 data (orbax stores plain arrays)."""
    def conv(x):
        if not _is_key(x):
            return x
        if isinstance(x, jax.ShapeDtypeStruct):
            return jax.eval_shape(jax.random.key_data, x)
        return jax.random.key_data(x)

    return jax.tree.map(conv, tree)


def _data_to_keys(restored: Any, template: Any) -> Any:
    def conv(r, t):
        return jax.random.wrap_key_data(r, impl=jax.random.key_impl(t)) if _is_key(t) else r

    return jax.tree.map(conv, restored, template)


def _uncommitted(tree: Any) -> Any:
    """Restored arrays -> uncommitted default-device arrays, like freshly computed ones. Orbax returns arrays
    committed to a device; jit lowers those with sharding annotations, i.e. to a different program than the
    one a fresh run compiled, which costs a full recompile (and misses the persistent compilation cache)."""
    return jax.tree.map(lambda x: jnp.asarray(np.asarray(x)), tree)


def _abstract(tree: Any) -> Any:
    """Shape-only restore target on this process's default device: a checkpoint written on another machine
    (a GPU run, read on a laptop) records that machine's devices, which orbax cannot place arrays on."""
    device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    return jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(np.shape(x), x.dtype, sharding=device) if not _is_key(x) else x, tree)


def policy_kind(params: Any) -> str:
    if isinstance(params, HierarchicalParams):
        return "hierarchical"
    if isinstance(params, PolicyParams):
        return "flat"
    raise TypeError(f"expected HierarchicalParams or PolicyParams, got {type(params).__name__}")


def policy_meta(params: Any, **extra: Any) -> dict:
    """The JSON that rebuilds `params`' structure: kind and the (low-level / flat) PolicyConfig."""

    config = params.low.config if isinstance(params, HierarchicalParams) else params.config
    return {"kind": policy_kind(params), "policy_config": to_jsonable(config), **to_jsonable(extra)}


def policy_template(meta: Mapping[str, Any]) -> Any:
    """Abstract (shape-only) policy pytree described by a checkpoint's meta JSON."""

    kind = meta.get("kind")
    if kind not in _POLICY_KINDS:
        raise ValueError(f"checkpoint meta has kind {kind!r}; expected one of {list(_POLICY_KINDS)}")
    config = from_jsonable(PolicyConfig, meta["policy_config"])
    init = init_hierarchical if kind == "hierarchical" else init_policy
    return jax.eval_shape(lambda: init(jax.random.PRNGKey(0), config))


# ------------------------------------------------------------------------------------------ checksums


def _files(step_dir: Path) -> list[str]:
    """The files of a checkpoint, relative to it, sorted (SHA256SUMS and its temporary files left out)."""
    out = []
    for root, dirs, names in os.walk(step_dir):
        dirs.sort()
        for name in names:
            rel = os.path.relpath(os.path.join(root, name), step_dir)
            if rel != CHECKSUMS and not (rel.startswith(f".{CHECKSUMS}.") and rel.endswith(".tmp")):
                out.append(rel)
    return sorted(out)


def _sha256(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def write_checksums(step_dir: str | Path) -> Path:
    """Write `step_dir`/SHA256SUMS: the SHA-256 of each of its files, in `sha256sum`'s format. Atomic (a temporary
    file renamed into place): a reader sees the whole list or none."""
    from rpl_jax.files import atomic_write_bytes

    step_dir = Path(step_dir)
    lines = "".join(f"{_sha256(step_dir / rel)}  {rel}\n" for rel in _files(step_dir))
    atomic_write_bytes(step_dir / CHECKSUMS, lines.encode())
    return step_dir / CHECKSUMS


_SUM_LINE = re.compile(r"([0-9a-f]{64}) [ *](.+)")


def _read_checksums(step_dir: Path) -> dict[str, str]:
    """{relative path: SHA-256} of SHA256SUMS; ValueError (the cause) when it does not read as one."""
    try:
        text = (step_dir / CHECKSUMS).read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise ValueError(f"{CHECKSUMS} does not read ({_one_line(err)})") from None
    sums = {}
    for i, line in enumerate(text.splitlines(), 1):
        m = _SUM_LINE.fullmatch(line)
        if not m or m.group(2).startswith("/") or ".." in Path(m.group(2)).parts:
            raise ValueError(f"{CHECKSUMS} is damaged (line {i} is not '<sha256>  <file>')")
        sums[m.group(2)] = m.group(1)
    if not text.endswith("\n") or not sums:
        raise ValueError(f"{CHECKSUMS} is cut short")
    return sums


def _check_sums(step_dir: Path, sums: dict[str, str]) -> str | None:
    """The first problem (one line) of the files SHA256SUMS lists, or None when all are there with their digest."""
    problems = []
    missing_items = sorted({rel.split("/")[0] for rel in sums if "/" in rel
                            and not (step_dir / rel.split("/")[0]).is_dir()})
    problems += [f"item {item}/ is missing" for item in missing_items]
    for rel, digest in sums.items():
        if "/" in rel and rel.split("/")[0] in missing_items:
            continue
        path = step_dir / rel
        if not path.is_file():
            marker = " (orbax's commit marker)" if path.name == "commit_success.txt" else ""
            problems.append(f"{rel} is missing{marker}")
            continue
        try:
            actual = _sha256(path)
        except OSError as err:
            problems.append(f"{rel} does not read ({err.strerror or _one_line(err)})")
            continue
        if actual != digest:
            problems.append(f"{rel} does not match its SHA-256 in {CHECKSUMS} (cut or changed)")
    if not problems:
        return None
    return problems[0] + (f" (and {len(problems) - 1} more)" if len(problems) > 1 else "")


# ------------------------------------------------------------------------------------------ verification


@dataclasses.dataclass(frozen=True)
class Intact:
    """A checkpoint that passed `verify`: its directory, step, meta JSON and the items it holds."""

    path: Path
    step: int
    meta: dict
    items: tuple[str, ...]
    checksummed: bool


def _read_meta(step_dir: Path) -> dict:
    path = step_dir / META_FILE
    if not (step_dir / "meta").is_dir():
        raise ValueError("item meta/ is missing")
    try:
        meta = json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"{META_FILE} is missing") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ValueError(f"{META_FILE} does not read ({_one_line(err)})") from None
    except json.JSONDecodeError as err:
        raise ValueError(f"{META_FILE} is not valid JSON ({err})") from None
    if not isinstance(meta, dict):
        raise ValueError(f"{META_FILE} holds a JSON {type(meta).__name__}, not an object")
    return meta


def _orbax_items(step_dir: Path) -> tuple[str, ...]:
    """The items `_CHECKPOINT_METADATA` says the checkpoint was written with (what is there when it is absent)."""
    path = step_dir / "_CHECKPOINT_METADATA"
    if not path.exists():
        return tuple(i for i in ITEMS if (step_dir / i).is_dir() or i in REQUIRED_ITEMS)
    try:
        handlers = json.loads(path.read_text())["item_handlers"]
        return tuple(sorted(handlers))
    except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError) as err:
        raise ValueError(f"_CHECKPOINT_METADATA does not read ({_one_line(err, 120)})") from None


def _read_item(item_dir: Path) -> None:
    """Read an orbax pytree item through its storage layer, for a checkpoint without SHA256SUMS: orbax's tree
    metadata must parse, and every value of its OCDBT database (tensorstore's: the manifest, the b-tree, the data
    files' byte ranges) must read. Raises ValueError (the cause). Synchronous tensorstore reads, not an orbax
    restore: a restore that fails leaves asyncio callbacks that print "Event loop is closed" tracebacks."""
    try:
        json.loads((item_dir / "_METADATA").read_text())["tree_metadata"]
    except FileNotFoundError:
        raise ValueError(f"{item_dir.name}/_METADATA is missing") from None
    except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError) as err:
        raise ValueError(f"{item_dir.name}/_METADATA does not read ({_one_line(err, 120)})") from None
    if not (item_dir / "manifest.ocdbt").exists():
        return  # not an OCDBT item (older orbax: a zarr folder per array); orbax reads it at restore
    import tensorstore as ts

    try:
        kv = ts.KvStore.open({"driver": "ocdbt", "base": f"file://{item_dir}/"}).result()
        for key in kv.list().result():
            kv.read(key).result()
    except Exception as err:  # noqa: BLE001 (tensorstore's errors are ValueErrors and RuntimeErrors)
        raise ValueError(f"item {item_dir.name}/ does not read ({_one_line(err, 200)})") from None


def verify(step_dir: str | Path) -> Intact:
    """The checkpoint `step_dir` if it is intact (see the module's docstring), else DamagedCheckpoint."""
    with _quiet_orbax():
        return _verify(Path(step_dir).absolute())


def _verify(step_dir: Path) -> Intact:
    try:
        step = int(step_dir.name)
    except ValueError:
        step = -1
    if not step_dir.is_dir():
        raise DamagedCheckpoint(step_dir, "it is not a directory")
    try:
        if (step_dir / CHECKSUMS).exists():
            problem = _check_sums(step_dir, _read_checksums(step_dir))
            if problem:
                raise ValueError(problem)
            items = tuple(i for i in ITEMS if (step_dir / i).is_dir())
            for item in REQUIRED_ITEMS:
                if item not in items:
                    raise ValueError(f"item {item}/ is missing")
            return Intact(step_dir, step, _read_meta(step_dir), items, True)
        items = _orbax_items(step_dir)
        for item in sorted(set(items) | set(REQUIRED_ITEMS)):
            if not (step_dir / item).is_dir():
                raise ValueError(f"item {item}/ is missing")
        meta = _read_meta(step_dir)
        for item in ("policy", "train_state"):
            if item in items:
                _read_item(step_dir / item)
        return Intact(step_dir, step, meta, tuple(i for i in ITEMS if i in items), False)
    except ValueError as err:
        raise DamagedCheckpoint(step_dir, str(err)) from None


def is_checkpoint_dir(path: Path) -> bool:
    """Whether `path` looks like one checkpoint (a `{step:012d}` name or orbax's files), not a folder of them."""
    return path.is_dir() and (bool(_STEP_NAME.fullmatch(path.name)) or (path / "_CHECKPOINT_METADATA").exists()
                              or (path / "meta").is_dir() or (path / "policy").is_dir())


def step_dirs(directory: str | Path) -> list[Path]:
    """The committed checkpoints of a directory (`{step:012d}/`; orbax's temporary directories left out), oldest
    first."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    return sorted(p for p in directory.iterdir() if _STEP_NAME.fullmatch(p.name) and p.is_dir())


@dataclasses.dataclass(frozen=True)
class Scan:
    """A directory's checkpoints: the newest intact one (None if none) and the damaged ones newer than it (all
    of them when none is intact), newest first, as (path, cause)."""

    directory: Path
    intact: Intact | None
    damaged: list[tuple[Path, str]]
    steps: list[int]


def scan(directory: str | Path) -> Scan:
    """Verify `directory`'s checkpoints newest first, up to the first intact one (older ones are not read)."""
    directory = Path(directory).absolute()
    dirs = step_dirs(directory)
    damaged = []
    for path in reversed(dirs):
        try:
            return Scan(directory, verify(path), damaged, [int(p.name) for p in dirs])
        except DamagedCheckpoint as err:
            damaged.append((path, err.cause))
    return Scan(directory, None, damaged, [int(p.name) for p in dirs])


def newest_intact(path: str | Path) -> tuple[Intact, list[tuple[Path, str]]]:
    """(the checkpoint to read, the damaged newer ones skipped) for a checkpoint or a folder of checkpoints.
    A checkpoint named itself must be intact (DamagedCheckpoint); a folder needs one intact checkpoint
    (NoIntactCheckpoint when it has checkpoints but none intact, FileNotFoundError when it has none)."""
    path = Path(path).absolute()
    if is_checkpoint_dir(path):
        return verify(path), []
    found = scan(path)
    if found.intact is None:
        if found.damaged:
            raise NoIntactCheckpoint(path, found.damaged)
        raise FileNotFoundError(f"{path}: neither a checkpoint nor a directory of checkpoints")
    return found.intact, found.damaged


def _resolve_checkpoint(path: str | Path) -> Path:
    """A `{step:012d}/` directory, or a run directory (-> its newest intact checkpoint)."""
    return newest_intact(path)[0].path


def checkpoint_meta(directory: str | Path, strict: bool = False) -> tuple[int, dict] | None:
    """(step, meta) of the newest intact checkpoint in `directory` (or of the checkpoint `directory` itself), read
    without orbax managers and without a word; None if there is none. A checkpoint named itself that is damaged
    raises DamagedCheckpoint; with `strict`, so does a folder whose checkpoints are all damaged
    (NoIntactCheckpoint) instead of giving None."""
    try:
        intact, _ = newest_intact(directory)
    except FileNotFoundError:
        return None
    except NoIntactCheckpoint:
        if strict:
            raise
        return None
    return intact.step, dict(intact.meta)


def read_train_state(step_dir: str | Path) -> Any:
    """The train_state item of an intact `{step:012d}/` checkpoint restored without a template: nested dicts of
    numpy arrays, for a tool that reads part of a run's state (`experiments.goal_policies`: a goal-batched run's
    per-goal policies) without rebuilding the rest of it."""
    try:
        with _quiet_orbax():
            return _ocp().StandardCheckpointer().restore(Path(step_dir).absolute() / "train_state")
    except Exception as err:  # noqa: BLE001 (one line naming the checkpoint and the cause)
        raise CheckpointError(f"cannot read the training state of checkpoint {step_dir}: {_one_line(err)}") from err


def load_policy(path: str | Path, template: Any = None) -> tuple[Any, dict]:
    """Rebuild a policy from a checkpoint alone.

    Args:
      path: a `{step:012d}/` checkpoint directory, or a run's checkpoint directory (its newest intact checkpoint;
        each damaged newer one is reported in one line on stderr).
      template: the policy's structure, for a checkpoint whose meta describes none (a goal-batched run's, which
        stores its RIL initialisation as its policy); default: the one its meta describes.

    Returns:
      (params, meta): `HierarchicalParams` or `PolicyParams` on the default device, and the meta JSON
      (kind, policy_config and whatever the run stored beside them).

    Raises:
      DamagedCheckpoint, NoIntactCheckpoint (one line naming the checkpoint and the cause), FileNotFoundError.
    """
    ocp = _ocp()
    intact, damaged = newest_intact(path)
    for where, cause in damaged:
        _say(f"warning: checkpoint {where} is damaged ({cause}); loading {intact.path}, the newest intact one")
    try:
        template = _abstract(policy_template(intact.meta) if template is None else template)
        with _quiet_orbax():
            params = ocp.StandardCheckpointer().restore(intact.path / "policy", template)
    except Exception as err:  # noqa: BLE001 (intact files that do not make this policy: say which, in one line)
        raise CheckpointError(f"cannot read the policy of checkpoint {intact.path}: {_one_line(err)}") from err
    return _uncommitted(params), dict(intact.meta)


# ------------------------------------------------------------------------------------------ writing


def save_policy(directory: str | Path, step: int, params: Any, meta: Mapping[str, Any]) -> None:
    """`directory` holding one policy checkpoint, `step` (a run's final policies: `load_policy` and
    experiments.evaluate read it alone). A run that derives it again (a resume after that stage) replaces it: the
    step's old folder is removed first, as orbax refuses to write a step that exists."""
    old = Path(directory) / f"{int(step):012d}"
    if old.exists():
        shutil.rmtree(old)
    ckpt = Checkpointer(directory, keep=1)
    try:
        ckpt.save(step, params, meta)
    finally:
        ckpt.close()


def file_system_cause(err: BaseException) -> str | None:
    """The file system's reason for a failed write ("No space left on device"), found in `err`, its causes or its
    text (orbax and tensorstore wrap OSErrors in their own errors); None when the failure is not the file system's."""
    seen, todo = set(), [err]
    while todo:
        e = todo.pop(0)
        if e is None or id(e) in seen:
            continue
        seen.add(id(e))
        if isinstance(e, OSError) and e.errno in _WRITE_ERRNOS:
            return e.strerror or os.strerror(e.errno)
        todo += [e.__cause__, e.__context__, *getattr(e, "exceptions", ())]
    text = str(err)
    for code in _WRITE_ERRNOS:
        if os.strerror(code) in text:
            return os.strerror(code)
    return None


class Checkpointer:
    """`{step:012d}/` checkpoints of one run directory (orbax, synchronous, atomic, last `keep` kept, each with its
    SHA256SUMS); reads take the newest intact checkpoint.

    Args:
      directory: the run's checkpoint directory (created if missing; never emptied here).
      keep: how many of the newest checkpoints to keep.
    """

    def __init__(self, directory: str | Path, keep: int = 3):
        ocp = _ocp()
        self.directory = Path(directory).absolute()
        self._keep = keep
        self._scan: Scan | None = None
        options = ocp.CheckpointManagerOptions(
            max_to_keep=keep, step_format_fixed_length=12, create=True, enable_async_checkpointing=False,
            cleanup_tmp_directories=True)
        try:
            with _quiet_orbax():
                self._mgr = ocp.CheckpointManager(self.directory, options=options)
        except Exception as err:
            cause = file_system_cause(err)
            if cause is None:
                raise
            raise CheckpointWriteError(f"cannot open checkpoint directory {self.directory}: {cause}") from err

    # -------------------------------------------------------------------------------------- writing

    def save(self, step: int, policy: Any, meta: Mapping[str, Any], train_state: Any = None) -> None:
        """Write checkpoint `step`: the policy, its meta JSON, optionally the full training state, and SHA256SUMS.
        A failure of the file system raises CheckpointWriteError once this step's partial files are removed."""
    
        ocp = _ocp()
        step = int(step)
        items = {"policy": ocp.args.StandardSave(policy), "meta": ocp.args.JsonSave(to_jsonable(meta))}
        if train_state is not None:
            items["train_state"] = ocp.args.StandardSave(_keys_to_data(train_state))
        self._scan = None
        final = self.directory / f"{step:012d}"
        existed = final.exists()
        try:
            with _quiet_orbax(), _held_stderr():
                self._mgr.save(step, args=ocp.args.Composite(**items), force=True)
                self._mgr.wait_until_finished()
            write_checksums(final)
        except Exception as err:
            cause = file_system_cause(err)
            _forget_orphans_of(self.directory)
            self._discard(step, final if not existed else None)
            if cause is None:
                raise
            raise CheckpointWriteError(f"cannot write checkpoint {step} to {self.directory}: {cause}") from err

    def _discard(self, step: int, final: Path | None) -> None:
        """Remove what a failed save of `step` left: orbax's temporary directories of it, and the checkpoint
        itself (`final`, which did not exist before) if orbax committed it but SHA256SUMS could not follow."""
        name = f"{step:012d}"
        leftovers = [p for p in self.directory.glob(f"{name}{TMP_MARK}*")]
        if final is not None and final.exists():
            leftovers.append(final)
        for p in leftovers:
            shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
        try:
            with _quiet_orbax():
                self._mgr.reload()
        except Exception:  # noqa: BLE001 (a directory that cannot be read now: the error already said why)
            pass

    # -------------------------------------------------------------------------------------- reading

    def _scanned(self) -> Scan:
        if self._scan is None:
            self._scan = scan(self.directory)
        return self._scan

    def latest_step(self) -> int | None:
        """The newest intact checkpoint's step (damaged newer ones are passed over), None if none is."""
        intact = self._scanned().intact
        return None if intact is None else intact.step

    def all_steps(self) -> list[int]:
        """Every committed checkpoint's step, intact or not."""
        return list(self._mgr.all_steps())

    def stored_paths(self, step: int | None = None) -> list[str] | None:
        """Key paths of the arrays (not the None leaves) of the training state in checkpoint `step` (default:
        the newest intact), as orbax lists them ("('rrf', 'relay_data', 'states')", ...); None if there is none
        or orbax's tree metadata is unreadable."""
        step = self.latest_step() if step is None else step
        path = self.directory / f"{step:012d}" / "train_state" / "_METADATA" if step is not None else None
        try:
            tree = json.loads(path.read_text())["tree_metadata"]
            return [k for k, v in tree.items() if v.get("value_metadata", {}).get("value_type") != "None"]
        except (AttributeError, OSError, KeyError, ValueError):
            return None

    def restore_train_state(self, template: Any, step: int | None = None) -> tuple[int, Any, dict]:
        """(step, training state shaped like `template`, meta) of checkpoint `step` (default: the newest intact
        one). Damaged checkpoints newer than it are reported (one line each), moved aside into
        `<directory>.damaged/` (the resumed run writes those steps again) and the resume is announced in one line."""
        ocp = _ocp()
        if step is None:
            found = self._scanned()
            if found.intact is None:
                if found.damaged:
                    raise NoIntactCheckpoint(self.directory, found.damaged)
                raise FileNotFoundError(f"no checkpoint in {self.directory}")
            intact = found.intact
            if found.damaged:
                for path, cause in found.damaged:
                    aside = self._move_aside(path)
                    where = f"moved it to {aside}" if aside else "left it in place (it could not be moved)"
                    _say(f"warning: checkpoint {path} is damaged ({cause}); {where}")
                _say(f"resuming from checkpoint {intact.path}, the newest intact one")
                self._scan = None
                with _quiet_orbax():
                    self._mgr.reload()
        else:
            intact = verify(self.directory / f"{int(step):012d}")
        if "train_state" not in intact.items:
            raise CheckpointError(f"checkpoint {intact.path} holds no training state (train_state/) to resume from")
        abstract = _abstract(_keys_to_data(template))
        try:
            with _quiet_orbax():
                out = self._mgr.restore(intact.step, args=ocp.args.Composite(
                    train_state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()))
        except Exception as err:
            cause = file_system_cause(err)
            if cause is None:
                raise
            raise CheckpointError(f"cannot read checkpoint {intact.path}: {cause}") from err
        return intact.step, _data_to_keys(_uncommitted(out.train_state), template), dict(out.meta)

    def _move_aside(self, path: Path) -> Path | None:
        """Move a damaged checkpoint into `<directory>.damaged/` (a fresh name there); None if it cannot be."""
        target_dir = self.directory.with_name(self.directory.name + ".damaged")
        target = target_dir / path.name
        n = 1
        while target.exists():
            target, n = target_dir / f"{path.name}.{n}", n + 1
        try:
            target_dir.mkdir(parents=True, exist_ok=True)
            os.rename(path, target)
        except OSError:
            return None
        return target

    def close(self) -> None:
        """Trim to the newest `keep` checkpoints (a run killed between a save and orbax's pruning, then resumed
        at its final checkpoint, saves nothing that would prune), when the newest is intact; then close."""
        dirs = step_dirs(self.directory)
        if len(dirs) > self._keep:
            self._scan = None
            intact = self._scanned().intact
            if intact is not None and intact.path == dirs[-1]:
                with _quiet_orbax():
                    for path in dirs[:-self._keep]:
                        self._mgr.delete(int(path.name))
                self._scan = None
        self._mgr.close()
