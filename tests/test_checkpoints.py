"""Damaged checkpoints and failed saves (experiments.checkpoints, through the drivers' experiments.common names).

A damaged newest checkpoint (flipped or cut data, a missing item, bad meta JSON, a cut manifest, removed commit
markers) is reported in one line naming it and the cause, and --resume, the check before it and `load_policy` all
take the newest intact one; with none intact there is one error line and nothing is touched. A save the file
system refuses (full, read-only) is one line naming step, directory and cause, leaves no temporary files, and the
checkpoints before it intact. `load_policy` rebuilds a policy from its checkpoint alone, a checkpoint written on
another machine (its devices recorded) loads here, and a kill -9 while a checkpoint is written leaves the one before
it the newest.

Cost model: the damage cases run on a small policy's checkpoints written in the test (a second each), the kill -9
on a child process that writes such checkpoints. The driver tests share one tiny `experiments.rpl` run (C MuJoCo
physics, 40-step episodes, 2 iterations: checkpoints 1 and 2) whose copies are damaged and resumed in process; the
full-disk run is a subprocess, for its exit status and exactly what reaches stderr.
"""

from __future__ import annotations

import errno
import os
import resource
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import checkpoints, common, evaluate, rpl
from rpl_jax.networks import HierarchicalParams, PolicyConfig, init_hierarchical, init_policy

from synthetic import kill9_when, tiny_rpl_work, tree_leaves_equal  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
STEPS = 40


def name(step: int) -> str:
    return f"{step:012d}"


def _host(x):
    return np.asarray(jax.random.key_data(x) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x)


def leaves_equal(a, b) -> bool:
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return jax.tree.structure(a) == jax.tree.structure(b) and all(
        np.array_equal(_host(x), _host(y)) for x, y in zip(la, lb))


def snapshot(directory: Path) -> dict[str, bytes]:
    return {str(p.relative_to(directory)): p.read_bytes() for p in sorted(directory.rglob("*")) if p.is_file()}


def leftovers(directory: Path) -> list[str]:
    """Temporary files and folders of a save (orbax's, and the atomic writes' `*.tmp`)."""
    return sorted(str(p.relative_to(directory)) for p in directory.rglob("*")
                  if checkpoints.TMP_MARK in p.name or p.name.endswith(".tmp"))


def stderr_lines(capsys) -> list[str]:
    return capsys.readouterr().err.strip().splitlines()


# ------------------------------------------------------------------------------------------- the damages


def _data_file(item: Path) -> Path:
    """The largest data file of an orbax OCDBT item: the arrays' bytes."""
    return max((item / "ocdbt.process_0" / "d").iterdir(), key=lambda p: p.stat().st_size)


def _flip(path: Path) -> None:
    data = bytearray(path.read_bytes())
    for i in range(len(data) // 2, len(data) // 2 + 8):
        data[i] ^= 0x5A
    path.write_bytes(bytes(data))


def _cut(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _remove_markers(step: Path) -> None:
    markers = list(step.rglob("commit_success.txt"))
    assert len(markers) >= 4  # the step's and each item's
    for marker in markers:
        marker.unlink()


# name -> (damage of a `{step}/` directory, words the cause must hold, the words without SHA256SUMS or None where
# that damage is not detectable then: orbax/tensorstore notice missing and cut files, not flipped bytes or
# removed commit markers)
DAMAGES = {
    "flipped_train_state": (lambda s: _flip(_data_file(s / "train_state")),
                            ("train_state/ocdbt.process_0/d/", "SHA-256"), None),
    "cut_train_state": (lambda s: _cut(_data_file(s / "train_state")), ("train_state/ocdbt.process_0/d/",),
                        ("item train_state/ does not read", "OUT_OF_RANGE")),
    "no_train_state": (lambda s: shutil.rmtree(s / "train_state"), ("item train_state/ is missing",),
                       ("item train_state/ is missing",)),
    "no_meta": (lambda s: shutil.rmtree(s / "meta"), ("item meta/ is missing",), ("item meta/ is missing",)),
    "bad_meta_json": (lambda s: (s / "meta" / "metadata").write_text('{"kind": "hierarchical", "polic'),
                      ("meta/metadata",), ("meta/metadata is not valid JSON",)),
    "cut_policy": (lambda s: _cut(_data_file(s / "policy")), ("policy/ocdbt.process_0/d/",),
                   ("item policy/ does not read",)),
    "cut_manifest": (lambda s: _cut(s / "train_state" / "manifest.ocdbt"), ("train_state/manifest.ocdbt",),
                     ("item train_state/ does not read", "train_state/manifest.ocdbt")),
    "no_commit_markers": (_remove_markers, ("commit_success.txt is missing", "commit marker"), None),
}


def _state(i: int):
    config = PolicyConfig(hidden=(8, 4))
    policy = init_hierarchical(jax.random.PRNGKey(i), config)
    return policy, {"params": policy, "key": jax.random.key(i), "counts": jnp.arange(1000.0) + i, "none": None}


def write_three(directory: Path, legacy: bool = False) -> Path:
    """Checkpoints 1, 2, 3 of a small policy and training state (`legacy`: without SHA256SUMS, as older runs)."""
    ckpt = common.Checkpointer(directory, keep=3)
    for step in (1, 2, 3):
        policy, state = _state(step)
        ckpt.save(step, policy, common.policy_meta(policy, iteration=step), train_state=state)
    ckpt.close()
    if legacy:
        for sums in directory.glob(f"*/{checkpoints.CHECKSUMS}"):
            sums.unlink()
    return directory


@pytest.mark.parametrize("legacy", [False, True], ids=["checksums", "legacy"])
@pytest.mark.parametrize("damage", list(DAMAGES))
def test_damaged_newest_is_reported_and_resume_takes_the_newest_intact(damage, legacy, tmp_path, capsys):
    fn, words, legacy_words = DAMAGES[damage]
    if legacy and legacy_words is None:
        pytest.skip("without SHA256SUMS this damage is not detectable (orbax reads it back without a word)")
    words = legacy_words if legacy else words
    directory = write_three(tmp_path / "checkpoints", legacy)
    fn(directory / name(3))
    capsys.readouterr()
    # The check before a run and the restore take the same checkpoint, without a word until the restore.
    assert common.checkpoint_meta(directory)[0] == 2
    assert checkpoints.scan(directory).damaged[0][0] == directory / name(3)
    ckpt = common.Checkpointer(directory)
    assert ckpt.latest_step() == 2 and stderr_lines(capsys) == []
    _, template = _state(0)
    step, restored, meta = ckpt.restore_train_state(template)
    assert step == 2 and meta["iteration"] == 2 and leaves_equal(restored, _state(2)[1])
    lines = stderr_lines(capsys)
    assert len(lines) == 2, lines
    assert lines[0].startswith(f"warning: checkpoint {directory / name(3)} is damaged (")
    for word in words:
        assert word in lines[0], (word, lines[0])
    aside = tmp_path / "checkpoints.damaged" / name(3)
    assert f"moved it to {aside}" in lines[0] and aside.is_dir()
    assert lines[1] == f"resuming from checkpoint {directory / name(2)}, the newest intact one"
    # The resumed run writes step 3 again, intact.
    policy, state = _state(3)
    ckpt.save(3, policy, common.policy_meta(policy, iteration=3), train_state=state)
    ckpt.close()
    assert checkpoints.verify(directory / name(3)).checksummed and common.checkpoint_meta(directory)[0] == 3


def test_checkpoints_without_checksums_resume_as_before(tmp_path, capsys):
    # Written before SHA256SUMS existed (or by a save killed between orbax's commit and the file): checked by orbax.
    directory = write_three(tmp_path / "checkpoints", legacy=True)
    intact = checkpoints.verify(directory / name(3))
    assert not intact.checksummed and intact.items == ("policy", "meta", "train_state")
    step, restored, _ = common.Checkpointer(directory).restore_train_state(_state(0)[1])
    assert step == 3 and leaves_equal(restored, _state(3)[1])
    loaded, meta = common.load_policy(directory)
    assert meta["iteration"] == 3 and leaves_equal(loaded, _state(3)[0])
    assert stderr_lines(capsys) == []


def test_checksums_are_sha256sum_format(tmp_path):
    directory = write_three(tmp_path / "checkpoints")
    sums = (directory / name(3) / checkpoints.CHECKSUMS).read_text().splitlines()
    listed = {line.split("  ", 1)[1] for line in sums}
    assert {"meta/metadata", "commit_success.txt", "_CHECKPOINT_METADATA", "policy/manifest.ocdbt",
            "train_state/manifest.ocdbt"} <= listed
    if shutil.which("sha256sum"):  # the standard tool checks a checkpoint by hand
        proc = subprocess.run(["sha256sum", "--quiet", "-c", checkpoints.CHECKSUMS], cwd=directory / name(3),
                              capture_output=True, text=True)
        assert proc.returncode == 0, proc.stdout + proc.stderr
    (directory / name(3) / checkpoints.CHECKSUMS).write_text(sums[0][:40] + "\n")  # the list itself damaged
    with pytest.raises(checkpoints.DamagedCheckpoint, match=f"{checkpoints.CHECKSUMS} is damaged"):
        checkpoints.verify(directory / name(3))


def test_none_intact_is_one_error_and_touches_nothing(tmp_path, capsys):
    directory = write_three(tmp_path / "checkpoints")
    for step, damage in ((3, "flipped_train_state"), (2, "no_meta"), (1, "cut_manifest")):
        DAMAGES[damage][0](directory / name(step))
    before = snapshot(tmp_path)
    assert common.checkpoint_meta(directory) is None  # "no checkpoint" for the callers that train one instead
    with pytest.raises(common.NoIntactCheckpoint) as err:
        common.checkpoint_meta(directory, strict=True)
    message = str(err.value)
    assert len(message.splitlines()) == 1 and message.startswith(f"no intact checkpoint in {directory}: ")
    for step, word in ((3, "train_state/ocdbt.process_0/d/"), (2, "item meta/ is missing"),
                       (1, "train_state/manifest.ocdbt")):
        assert f"{name(step)} (" in message and word in message, (word, message)
    ckpt = common.Checkpointer(directory)
    assert ckpt.latest_step() is None
    with pytest.raises(common.NoIntactCheckpoint, match="no intact checkpoint in"):
        ckpt.restore_train_state(_state(0)[1])
    with pytest.raises(common.NoIntactCheckpoint, match="no intact checkpoint in"):
        common.load_policy(directory)
    ckpt.close()
    assert stderr_lines(capsys) == [] and snapshot(tmp_path) == before


def test_load_policy_of_a_damaged_checkpoint_is_one_line(tmp_path, capsys):
    directory = write_three(tmp_path / "checkpoints")
    DAMAGES["cut_policy"][0](directory / name(3))
    capsys.readouterr()
    with pytest.raises(common.DamagedCheckpoint) as err:  # the checkpoint named itself
        common.load_policy(directory / name(3))
    assert str(err.value).startswith(f"checkpoint {directory / name(3)} is damaged: policy/ocdbt.process_0/d/")
    assert len(str(err.value).splitlines()) == 1
    loaded, meta = common.load_policy(directory)  # the folder: its newest intact checkpoint, said in one line
    assert meta["iteration"] == 2 and leaves_equal(loaded, _state(2)[0])
    lines = stderr_lines(capsys)
    assert len(lines) == 1 and lines[0].startswith(f"warning: checkpoint {directory / name(3)} is damaged (")
    assert lines[0].endswith(f"loading {directory / name(2)}, the newest intact one")
    assert (directory / name(3)).is_dir()  # a reader moves nothing


def test_evaluate_on_a_damaged_checkpoint_is_one_line(tmp_path, monkeypatch, capsys):
    directory = write_three(tmp_path / "checkpoints")
    for step in (1, 2, 3):
        DAMAGES["bad_meta_json"][0](directory / name(step))
    monkeypatch.setattr(evaluate, "main", lambda config: pytest.fail("reached main"))
    for where, words in ((directory / name(3), (str(directory / name(3)), "is damaged", "meta/metadata")),
                         (directory, (f"no intact checkpoint in {directory}", "meta/metadata"))):
        with pytest.raises(SystemExit) as err:
            evaluate.cli([str(where), "--goal=microwave"])
        assert err.value.code == 2
        lines = stderr_lines(capsys)
        assert len(lines) == 1 and lines[0].startswith("error: "), lines
        for word in words:
            assert word in lines[0], (word, lines[0])


# ------------------------------------------------------------------------------------------ failed saves


def _two_and_a_failure(directory: Path, fail) -> tuple[Exception, dict, common.Checkpointer]:
    """Checkpoints 1 and 2, then `fail()` (a context manager) around the save of 3: (its error, the files of 1
    and 2 before it, the Checkpointer)."""
    ckpt = common.Checkpointer(directory, keep=3)
    for step in (1, 2):
        policy, state = _state(step)
        ckpt.save(step, policy, common.policy_meta(policy, iteration=step), train_state=state)
    before = snapshot(directory)
    policy, state = _state(3)
    with fail(), pytest.raises(common.CheckpointWriteError) as err:
        ckpt.save(3, policy, common.policy_meta(policy, iteration=3), train_state=state)
    return err.value, before, ckpt


def _check_failed_save(directory: Path, err, before, ckpt, cause: str, capsys) -> None:
    assert str(err) == f"cannot write checkpoint 3 to {directory}: {cause}"
    assert stderr_lines(capsys) == []  # orbax's threads' tracebacks held back: the error's one line says it
    assert leftovers(directory) == [] and snapshot(directory) == before
    assert common.checkpoint_meta(directory)[0] == 2 and checkpoints.verify(directory / name(2)).checksummed
    policy, state = _state(3)  # the directory works again once the file system does
    ckpt.save(3, policy, common.policy_meta(policy, iteration=3), train_state=state)
    ckpt.close()
    assert common.checkpoint_meta(directory)[0] == 3


def test_disk_full_during_the_write(tmp_path, capsys):
    # A real write failure in the middle of orbax's save (tensorstore's data files): files larger than 4 kB fail
    # with EFBIG, as a full disk fails them with ENOSPC.
    import contextlib

    @contextlib.contextmanager
    def file_size_limit():
        soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
        previous = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (4096, hard))
        try:
            yield
        finally:
            resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
            signal.signal(signal.SIGXFSZ, previous)

    directory = tmp_path / "checkpoints"
    err, before, ckpt = _two_and_a_failure(directory, file_size_limit)
    _check_failed_save(directory, err, before, ckpt, os.strerror(errno.EFBIG), capsys)


def test_disk_full_after_orbax_committed(tmp_path, monkeypatch, capsys):
    # The disk fills between orbax's commit and SHA256SUMS: the checkpoint without its checksums is removed.
    import contextlib

    @contextlib.contextmanager
    def full():
        def no_space(step_dir):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(Path(step_dir) / checkpoints.CHECKSUMS))

        with monkeypatch.context() as m:
            m.setattr(checkpoints, "write_checksums", no_space)
            yield

    directory = tmp_path / "checkpoints"
    err, before, ckpt = _two_and_a_failure(directory, full)
    _check_failed_save(directory, err, before, ckpt, "No space left on device", capsys)


def test_read_only_directory(tmp_path, monkeypatch, capsys):
    import contextlib

    directory = tmp_path / "checkpoints"

    @contextlib.contextmanager
    def read_only():
        directory.chmod(0o555)
        try:
            if os.access(directory, os.W_OK):  # root: permissions do not stop it; the kernel's refusal, by hand
                real_mkdir = os.mkdir

                def refuse(path, *args, **kwargs):
                    if str(path).startswith(str(directory)):
                        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(path))
                    return real_mkdir(path, *args, **kwargs)

                with monkeypatch.context() as m:
                    m.setattr(os, "mkdir", refuse)
                    yield
            else:
                yield
        finally:
            directory.chmod(0o755)

    err, before, ckpt = _two_and_a_failure(directory, read_only)
    _check_failed_save(directory, err, before, ckpt, "Permission denied", capsys)


# --------------------------------------------------------------- load_policy, other machines, kill -9


def _small_policies():
    config = PolicyConfig(hidden=(8, 4), init_log_std=-0.5)
    hier = init_hierarchical(jax.random.PRNGKey(1), config)
    # Non-trivial normaliser constants, so that they are checked too.
    hier = hier.replace(low=hier.low.replace(normalizer=jax.tree.map(lambda x: x * 1.5 + 0.25, hier.low.normalizer)))
    flat = init_policy(jax.random.PRNGKey(2), config)
    return config, hier, flat


def test_load_policy_rebuilds_from_checkpoint_alone(tmp_path):
    config, hier, flat = _small_policies()
    for name, params in (("hier", hier), ("flat", flat)):
        ckpt = common.Checkpointer(tmp_path / name, keep=2)
        ckpt.save(5, params, common.policy_meta(params, note=name))
        ckpt.close()
        for where in (tmp_path / name, tmp_path / name / f"{5:012d}"):
            loaded, meta = common.load_policy(where)
            assert meta["kind"] == common.policy_kind(params) and meta["note"] == name
            assert type(loaded) is type(params)
            assert tree_leaves_equal(loaded, params)
    loaded, _ = common.load_policy(tmp_path / "hier")
    assert isinstance(loaded, HierarchicalParams) and loaded.low.config == config
    assert loaded.high.config.act_dim == config.goal_dim
    with pytest.raises(FileNotFoundError):
        common.load_policy(tmp_path / "nowhere")


def test_checkpoint_from_another_machine_loads_here(tmp_path):
    # A GPU run's checkpoint records its devices (cuda:0); read on a CPU-only machine it must still load, both
    # the policy (load_policy) and the training state (--resume). Found with a checkpoint from an H200.
    import re

    _, hier, _ = _small_policies()
    state = {"params": hier, "key": jax.random.PRNGKey(3), "step": jnp.arange(4)}
    ckpt = common.Checkpointer(tmp_path / "run", keep=2)
    ckpt.save(7, hier, common.policy_meta(hier), train_state=state)
    ckpt.close()
    files = list((tmp_path / "run").rglob("_sharding"))
    assert files
    for f in files:  # what the GPU machine wrote
        f.write_text(re.sub(r'device_str\\": \\"[^\\"]*\\"', r'device_str\\": \\"cuda:0\\"', f.read_text()))
    assert all("cuda:0" in f.read_text() for f in files)
    from experiments import checkpoints

    checkpoints.write_checksums(tmp_path / "run" / f"{7:012d}")  # the GPU machine's SHA256SUMS, of its _sharding
    loaded, _ = common.load_policy(tmp_path / "run")
    assert tree_leaves_equal(loaded, hier)
    step, restored, _ = common.Checkpointer(tmp_path / "run").restore_train_state(state)
    assert step == 7 and tree_leaves_equal(restored["params"], hier)
    np.testing.assert_array_equal(jax.random.key_data(restored["key"]) if jnp.issubdtype(
        restored["key"].dtype, jax.dtypes.prng_key) else restored["key"], state["key"])
    np.testing.assert_array_equal(restored["step"], np.arange(4))


_KILL_CHILD = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    import jax
    from experiments import common
    from rpl_jax.networks import PolicyConfig, init_hierarchical
    from orbax.checkpoint._src.path import async_path

    directory, marker = Path(sys.argv[1]), Path(sys.argv[2])
    config = PolicyConfig(hidden=(8, 4))
    ckpt = common.Checkpointer(directory, keep=3)
    ckpt.save(1, init_hierarchical(jax.random.PRNGKey(1), config), {"kind": "hierarchical",
              "policy_config": common.to_jsonable(config)})

    async def stuck_rename(*args, **kwargs):  # checkpoint 2 is fully written but never committed
        marker.write_text("writing")
        time.sleep(600)

    async_path.rename = stuck_rename
    ckpt.save(2, init_hierarchical(jax.random.PRNGKey(2), config), {"kind": "hierarchical",
              "policy_config": common.to_jsonable(config)})
""")


def test_kill_during_checkpoint_keeps_newest_complete(tmp_path):
    """kill -9 while orbax writes a checkpoint: the previous one stays the newest, load_policy and the
    manager ignore the leftover temporary directory, and the next Checkpointer deletes it."""
    directory, marker = tmp_path / "ckpts", tmp_path / "marker"
    child = subprocess.Popen([sys.executable, "-c", _KILL_CHILD, str(directory), str(marker)], cwd=REPO,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    kill9_when(child, marker.exists, timeout=120, interval=0.2)  # the child reached the commit
    leftovers = [p.name for p in directory.iterdir() if ".orbax-checkpoint-tmp" in p.name]
    assert leftovers, sorted(p.name for p in directory.iterdir())
    config = PolicyConfig(hidden=(8, 4))
    expected = init_hierarchical(jax.random.PRNGKey(1), config)
    loaded, meta = common.load_policy(directory)
    assert meta["kind"] == "hierarchical" and tree_leaves_equal(loaded, expected)
    assert common._resolve_checkpoint(directory).name == f"{1:012d}"
    ckpt = common.Checkpointer(directory)
    assert ckpt.latest_step() == 1 and ckpt.all_steps() == [1]
    ckpt.save(2, expected, common.policy_meta(expected))
    assert ckpt.all_steps() == [1, 2]
    ckpt.close()
    assert not [p for p in directory.iterdir() if ".orbax-checkpoint-tmp" in p.name]


# ------------------------------------------------------------------------------------------ the drivers


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> dict:
    return tiny_rpl_work(tmp_path_factory.mktemp("checkpoints"), STEPS, "--physics=c", "--no-video")


@pytest.fixture(scope="module")
def finished(work) -> Path:
    """A finished tiny run: checkpoints 1 and 2 (and its RIL in the cache, for the runs below)."""
    run_dir = work["root"] / "finished"
    rpl.cli(work["base"] + [f"--run-dir={run_dir}"])
    assert [p.name for p in checkpoints.step_dirs(run_dir / "checkpoints")] == [name(1), name(2)]
    return run_dir


def copy_run(finished: Path, tmp_path: Path) -> Path:
    run_dir = tmp_path / "run"
    shutil.copytree(finished, run_dir)
    return run_dir


@pytest.mark.parametrize("damage", ["flipped_train_state", "no_meta"])
def test_driver_resumes_from_the_newest_intact_checkpoint(damage, work, finished, tmp_path, capsys):
    # Before: a flipped byte resumed silently from different numbers; a missing meta/ passed the check (which
    # skipped that checkpoint) and then failed the restore (which did not) with a long traceback.
    run_dir = copy_run(finished, tmp_path)
    ckpts = run_dir / "checkpoints"
    DAMAGES[damage][0](ckpts / name(2))
    capsys.readouterr()
    summary = rpl.cli(work["base"] + [f"--run-dir={run_dir}", "--resume"])
    out, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert len(lines) == 2, err
    assert lines[0].startswith(f"warning: checkpoint {ckpts / name(2)} is damaged (")
    assert DAMAGES[damage][1][0] in lines[0]
    assert lines[1] == f"resuming from checkpoint {ckpts / name(1)}, the newest intact one"
    assert f"resumed {run_dir} at iteration 1" in out
    assert summary["iterations"] == 2 and (run_dir / "checkpoints.damaged" / name(2)).is_dir()
    # Iteration 2 trained again from checkpoint 1 gives the finished run's policy, in an intact checkpoint.
    assert checkpoints.verify(ckpts / name(2)).checksummed
    assert leaves_equal(common.load_policy(ckpts)[0], common.load_policy(finished / "checkpoints")[0])
    rows = common.read_metrics(run_dir / "metrics.jsonl")
    assert [r["iteration"] for r in rows if "rrf/success" in r] == [1, 2]


def test_driver_with_no_intact_checkpoint_is_one_line_and_touches_nothing(work, finished, tmp_path, monkeypatch,
                                                                           capsys):
    run_dir = copy_run(finished, tmp_path)
    DAMAGES["cut_train_state"][0](run_dir / "checkpoints" / name(2))
    DAMAGES["bad_meta_json"][0](run_dir / "checkpoints" / name(1))
    before = snapshot(run_dir)
    monkeypatch.setattr(rpl, "main", lambda config: pytest.fail("reached main"))
    with pytest.raises(SystemExit) as err:
        rpl.cli(work["base"] + [f"--run-dir={run_dir}", "--resume"])
    assert err.value.code == 2
    lines = stderr_lines(capsys)
    assert len(lines) == 1, lines
    assert lines[0].startswith(f"error: --resume: {run_dir} has no intact checkpoint to resume from: ")
    assert f"{name(2)} (train_state/ocdbt.process_0/d/" in lines[0] and f"{name(1)} (meta/metadata" in lines[0]
    assert snapshot(run_dir) == before


_FULL_DISK_CHILD = textwrap.dedent("""
    import resource, signal, sys
    from experiments import checkpoints, rpl

    save = checkpoints.Checkpointer.save

    def save_on_a_full_disk(self, step, *args, **kwargs):
        if step == 2:  # from here on no file may grow past 4 kB (EFBIG, as ENOSPC on a full disk)
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
            resource.setrlimit(resource.RLIMIT_FSIZE, (4096, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
        return save(self, step, *args, **kwargs)

    checkpoints.Checkpointer.save = save_on_a_full_disk
    rpl.cli(sys.argv[1:])
""")


def test_driver_on_a_full_disk_is_one_line(work, finished, tmp_path):
    run_dir = tmp_path / "run"
    args = [*work["base"], "--no-evaluate", f"--run-dir={run_dir}"]
    proc = subprocess.run([sys.executable, "-c", _FULL_DISK_CHILD, *args], cwd=REPO, capture_output=True, text=True,
                          timeout=300)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 1, proc.stderr[-3000:]
    assert lines == [f"error: cannot write checkpoint 2 to {run_dir / 'checkpoints'}: File too large"], lines
    ckpts = run_dir / "checkpoints"
    assert [p.name for p in checkpoints.step_dirs(ckpts)] == [name(1)] and leftovers(ckpts) == []
    assert checkpoints.verify(ckpts / name(1)).checksummed


def test_close_trims_to_keep_when_the_newest_is_intact(tmp_path):
    """A kill between a save and orbax's pruning leaves keep + 1 checkpoints; a run that then saves nothing
    (resumed at its final checkpoint) trims them when it closes, but never while the newest is damaged."""
    d = write_three(tmp_path / "c")
    common.Checkpointer(d, keep=2).close()
    assert [p.name for p in checkpoints.step_dirs(d)] == ["000000000002", "000000000003"]
    d2 = write_three(tmp_path / "c2")
    _cut(_data_file(d2 / "000000000003" / "policy"))
    common.Checkpointer(d2, keep=2).close()
    assert len(checkpoints.step_dirs(d2)) == 3  # the fallbacks stay
