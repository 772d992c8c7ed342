"""End-to-end tests of the experiment jobs (experiments.rpl, experiments.imitation) and their plumbing
(experiments.common: checkpoints, load_policy, CLI errors, metrics, plots, videos).

Cost model: on a CPU the MJX kitchen programs take ~20 s to trace and 1-3 minutes to compile, so the
module compiles each only once (runs in one process share the memoised jitted functions, processes share
conftest.py's persistent compilation cache). Every run uses the tiny preset's shapes (2 rollouts, H = 30)
with 40-step episodes, on a small synthetic play-data file written here (independent of the scripted
generator), and the module-scoped fixtures run, in this order:
  full_run      the uninterrupted run (RIL init, 2 RRF iterations, evaluations, plot, video): compiles the RRF
                chunk and the evaluation;
  resumed_run   the same run stopped after 1 iteration (--stop-after), a half-written checkpoint and a torn
                metrics line planted as a kill would leave them, then --resume (both in process: the resume
                restores everything from disk; the slow test below does it with kill -9 and fresh processes);
  imitation_run experiments.imitation on the same shapes, evaluated in C MuJoCo (the CPU route; its MJX
                evaluation, `evaluation.make_evaluator`, is `full_run`'s for the relay policy, and is checked for both
                policy kinds against `rollout.evaluate` on the toy env: an MJX compile of the flat evaluation
                here cost ~90 s of the 2-core CI machine).
CLI error tests run in process (no compile may happen: counted with jax.monitoring) and, for the exact
stderr and exit status, in a subprocess.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import common, datasets, evaluate, evaluation, imitation, rpl, training
from rpl_jax import baselines as BL
from rpl_jax import c_rollout
from rpl_jax import goals as G
from rpl_jax import play_data
from rpl_jax.networks import HierarchicalParams, PolicyConfig, PolicyParams, init_hierarchical, init_policy
from rpl_jax.relabel import make_relay_data

REPO = Path(__file__).resolve().parent.parent
CLI_SECONDS = 20.0  # a bad flag must fail within this, compile-free
from synthetic import one_error_line, synthetic_play_data, tiny_rpl_work  # noqa: E402

STEPS = 40  # episode length of the MJX runs

# Backend compiles in this process (a persistent-cache hit does not count).
_COMPILES = [0]


def _on_duration(event: str, duration: float, **kwargs) -> None:
    if event == "/jax/core/compile/backend_compile_duration":
        _COMPILES[0] += 1


jax.monitoring.register_event_duration_secs_listener(_on_duration)


# ------------------------------------------------------------------------------------------ helpers


def run_in_process(fn, args: list[str]) -> tuple[object, str, float]:
    """fn(args) with stdout captured: (return value, stdout, seconds)."""
    out = io.StringIO()
    t0 = time.time()
    with contextlib.redirect_stdout(out):
        result = fn(args)
    return result, out.getvalue(), time.time() - t0


def run_cli_subprocess(module: str, args: list[str], timeout: float = 600) -> tuple[subprocess.CompletedProcess, float]:
    env = dict(os.environ)
    env.pop("JAX_LOG_COMPILES", None)
    t0 = time.time()
    proc = subprocess.run([sys.executable, "-m", module, *args], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=timeout)
    return proc, time.time() - t0


def snapshot(directory: Path) -> dict[str, tuple[int, int]]:
    """Every file under directory -> (size, mtime_ns)."""
    return {str(p.relative_to(directory)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in sorted(directory.rglob("*")) if p.is_file()}


def named_leaves(tree) -> dict[str, np.ndarray]:
    """Leaves by path of attribute / key names, so that a dataclass pytree and its template-free orbax
    restore (nested dicts, keys sorted) compare."""
    def name(k):
        for attr in ("name", "key", "idx"):
            if hasattr(k, attr):
                return str(getattr(k, attr))
        return str(k)

    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    return {"/".join(name(k) for k in path): np.asarray(x) for path, x in flat}


def named_leaves_equal(a, b) -> bool:
    na, nb = named_leaves(a), named_leaves(b)
    return na.keys() == nb.keys() and all(np.array_equal(na[k], nb[k]) for k in na)


def tree_leaves_equal(a, b) -> bool:
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return (jax.tree.structure(a) == jax.tree.structure(b)
            and all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb)))


def raw_train_state(checkpoint: Path):
    """The train_state item of a `{step:012d}/` checkpoint, restored without a template (plain arrays)."""
    import orbax.checkpoint as ocp

    return ocp.StandardCheckpointer().restore(checkpoint / "train_state")


def metric_rows(path: Path) -> list[dict]:
    """metrics.jsonl rows without the wall-clock entries."""
    return [{k: v for k, v in r.items() if k != "time_per_iteration"} for r in common.read_metrics(path)]


# ----------------------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> dict:
    # The tiny preset with 40-step episodes (segments of H = 30 and 10 steps); evaluations at every iteration (and
    # the final one).
    return tiny_rpl_work(tmp_path_factory.mktemp("experiments"), STEPS, "--eval-every=1", "--physics=mjx")


@pytest.fixture(scope="module")
def full_run(work) -> dict:
    run_dir = work["root"] / "full"
    summary, out, seconds = run_in_process(rpl.cli, work["base"] + [f"--run-dir={run_dir}", "--video"])
    print(f"full run: {seconds:.0f}s")
    return {"dir": run_dir, "summary": summary, "stdout": out, "seconds": seconds}


@pytest.fixture(scope="module")
def resumed_run(work, full_run) -> dict:
    run_dir = work["root"] / "resumed"
    args = work["base"] + [f"--run-dir={run_dir}", "--no-video"]
    first, out1, s1 = run_in_process(rpl.cli, args + ["--stop-after=1"])
    ckpts = run_dir / "checkpoints"
    after_stop = {"result": first, "steps": sorted(p.name for p in ckpts.glob("[0-9]" * 12)),
                  "rows": metric_rows(run_dir / "metrics.jsonl")}
    # What a kill -9 during the next checkpoint and metrics line leaves behind: orbax's unfinished temporary
    # directory (with a corrupt item) and a torn last line.
    tmp = ckpts / "000000000002.orbax-checkpoint-tmp-1234567890"
    (tmp / "policy").mkdir(parents=True)
    (tmp / "policy" / "garbage").write_bytes(b"\x00" * 100)
    (tmp / "meta").mkdir()
    with open(run_dir / "metrics.jsonl", "a") as f:
        f.write('{"iteration": 2, "npg/kl": 0.0')
    planted = {"tmp": tmp, "newest_before_resume": common._resolve_checkpoint(ckpts).name}
    second, out2, s2 = run_in_process(rpl.cli, args + ["--resume"])
    print(f"stopped run {s1:.0f}s, resumed run {s2:.0f}s")
    return {"dir": run_dir, "after_stop": after_stop, "planted": planted, "summary": second, "stdout": out2,
            "seconds": (s1, s2)}


@pytest.fixture(scope="module")
def imitation_run(work, full_run) -> dict:
    out_dir, run_dir = work["root"] / "results", work["root"] / "imitation"
    args = ["--preset", "tiny", f"--data.dataset={work['dataset']}", f"--data.cache-dir={work['cache']}",
            f"--env.episode-length={STEPS}", "--steps=20", "--chunk-steps=20", "--seed=3", "--no-progress",
            "--eval-physics=c", f"--out-dir={out_dir}", f"--run-dir={run_dir}"]
    report, out, seconds = run_in_process(imitation.cli, args)
    print(f"imitation run: {seconds:.0f}s")
    return {"report": report, "stdout": out, "out_dir": out_dir, "run_dir": run_dir, "args": args}


# ------------------------------------------------------------------------------ CLI errors (no compile)

_VALID_ELEMENTS = ("microwave", "kettle", "light switch", "slide cabinet")


@pytest.mark.parametrize("args, expected", [
    (["--goal=bogus"], ("bogus",) + _VALID_ELEMENTS),
    (["--goal=kettle,light,kettle"], ("twice", "kettle") + _VALID_ELEMENTS),
    (["--goal="], ("empty goal",) + _VALID_ELEMENTS),
    (["--variant=bogus"], ("bogus", "npg", "dapg", "iril")),
    (["--finetune=bogus"], ("low", "both")),
    (["--preset=bogus"], ("bogus", "tiny", "paper")),
    (["--preset"], ("--preset", "tiny", "paper")),
    (["--no-such-flag=1"], ("--no-such-flag", "--help")),
    (["--varient=dapg"], ("--varient", "did you mean --variant?")),
    (["--iterations=abc"], ("--iterations", "abc")),
    (["--iterations=3", "--iters-per-chunk=2"], ("--iterations", "multiple")),
    (["--env.episode-length=30"], ("--env.episode-length", "--num-steps")),
    (["--ril.method=gcbc"], ("ril", "experiments.imitation")),
    (["--data.dataset=/nonexistent/play.npz"], ("/nonexistent/play.npz", "does not exist")),
    (["--ril-checkpoint=/nonexistent/ckpt"], ("--ril-checkpoint", "no checkpoint")),
    (["--data.goal-state=bogus"], ("--data.goal-state", "play", "init")),
    (["--ril.lr-schedule=bogus"], ("lr_schedule", "cosine", "constant")),
    (["--physics=gpu"], ("--physics", "auto", "mjx", "c")),
    (["--physics-threads=-1"], ("--physics-threads", ">= 0")),
    (["--env.model.engine=cuda"], ("engine", "auto", "jax", "warp")),
    (["--env.model.engine=warp"], ("engine='warp'", "engine='jax'")),  # no GPU here (or no warp-lang)
    (["--env.model.scene=stock", "--env.model.engine=jax"], ("scene='stock' needs engine='warp'",)),
    (["--data.scene=full"], ("--data.scene", "edited", "stock")),
])
def test_rpl_bad_input_fails_fast_in_one_line(args, expected, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(rpl, "main", lambda config: pytest.fail(f"{args} reached main"))
    run_dir = tmp_path / "run"
    compiles, t0 = _COMPILES[0], time.time()
    with pytest.raises(SystemExit) as err:
        rpl.cli(args + [f"--run-dir={run_dir}", f"--data.cache-dir={tmp_path / 'cache'}"])
    one_error_line(err, capsys, *expected)
    assert _COMPILES[0] == compiles, "a compile happened before the error"
    assert time.time() - t0 < CLI_SECONDS
    assert not run_dir.exists() and not (tmp_path / "cache").exists()


@pytest.mark.parametrize("args, expected", [
    (["--methods", "ril", "bogus"], ("bogus", "ril", "gcbc_relabel", "gcbc")),
    (["--methods", "ril", "ril"], ("repeat",)),
    (["--goals", "kettle,bogus"], ("bogus",) + _VALID_ELEMENTS),
    (["--preset=bogus"], ("tiny", "paper")),
    (["--steps=0"], ("--steps",)),
    (["--eval-physics=gpu"], ("--eval-physics", "mjx", "c")),
    (["--high-period=-1"], ("--high-period", "W_l")),
])
def test_imitation_bad_input_fails_fast_in_one_line(args, expected, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(imitation, "main", lambda config: pytest.fail(f"{args} reached main"))
    compiles = _COMPILES[0]
    with pytest.raises(SystemExit) as err:
        imitation.cli(args + [f"--run-dir={tmp_path / 'runs'}", f"--out-dir={tmp_path / 'out'}"])
    one_error_line(err, capsys, *expected)
    assert _COMPILES[0] == compiles
    assert not (tmp_path / "runs").exists() and not (tmp_path / "out").exists()


def test_stored_configs_rebuild_from_json():
    # A run's config.json / checkpoint meta back to the dataclasses: equal after a JSON round trip (tuples, nested
    # configs), newer fields at their defaults when an old file lacks them, fields since removed dropped.
    for config in (rpl.PRESETS["paper"], rpl.PRESETS["tiny"].env, PolicyConfig(hidden=(64, 32)),
                   datasets.DataConfig(dataset="x.npz", w_low=15)):
        stored = json.loads(json.dumps(common.to_jsonable(config)))
        assert common.from_jsonable(type(config), stored) == config
    old = common.to_jsonable(rpl.PRESETS["paper"].env)
    del old["reset_noise"]
    old["model"]["removed_field"] = 1
    rebuilt = common.from_jsonable(type(rpl.PRESETS["paper"].env), old)
    assert rebuilt == rpl.PRESETS["paper"].env and rebuilt.reset_noise == 0.0


def test_fingerprint_leaves_out_fields_added_at_their_old_value():
    # A run made before --env.reset-noise existed must still --resume: the field is left out of the fingerprint
    # while it is 0 (the old fixed start), and counts once it is not.
    base = rpl.PRESETS["tiny"]
    fields = common.to_jsonable(base)
    slim = common.without_added_defaults(fields)
    assert "reset_noise" in fields["env"] and "reset_noise" not in slim["env"]
    assert {k: v for k, v in slim["env"].items() if k != "model"} == {
        k: v for k, v in fields["env"].items() if k not in ("reset_noise", "model")}
    added = {k.rpartition(".")[2] for k in common.ADDED_FIELDS if k.startswith("env.model.")}
    assert slim["env"]["model"] == {k: v for k, v in fields["env"]["model"].items() if k not in added}
    noisy = dataclasses.replace(base, env=dataclasses.replace(base.env, reset_noise=0.1))
    assert "reset_noise" in common.without_added_defaults(common.to_jsonable(noisy))["env"]
    assert rpl.fingerprint(noisy) != rpl.fingerprint(base)


def test_cli_error_subprocess_one_stderr_line(tmp_path):
    """The real command line: exit status 2 and exactly one stderr line, fast (imports included)."""
    proc, seconds = run_cli_subprocess("experiments.rpl", ["--goal=microwave,bogus", f"--run-dir={tmp_path / 'r'}"])
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "kettle" in lines[0], proc.stderr
    assert seconds < CLI_SECONDS
    assert not (tmp_path / "r").exists()


def test_importing_common_sets_xla_defaults_the_users_flags_win():
    """Deterministic GPU ops on by default (GPU runs repeat bit for bit); a flag XLA_FLAGS names is left alone."""
    code = "import os, experiments.common; print(os.environ['XLA_FLAGS'])"

    def flags(xla_flags: str | None) -> list[str]:
        env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
        env.update({} if xla_flags is None else {"XLA_FLAGS": xla_flags})
        return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True,
                              cwd=Path(__file__).resolve().parents[1]).stdout.split()

    assert "--xla_gpu_deterministic_ops=true" in flags(None)
    mine = flags("--xla_gpu_deterministic_ops=false --xla_cpu_use_fusion_emitters=true")
    assert mine[:2] == ["--xla_gpu_deterministic_ops=false", "--xla_cpu_use_fusion_emitters=true"] and len(mine) == 2


def test_help_works():
    proc, _ = run_cli_subprocess("experiments.rpl", ["--help"])
    assert proc.returncode == 0, proc.stderr
    for flag in ("--goal", "--variant", "--resume", "--stop-after", "--num-rollouts", "--data.dataset", "tiny|cpu|paper"):
        assert flag in proc.stdout, flag
    # The choice flags list their choices (typing.Literal fields, one tuple of names each).
    for choices in ("--variant {npg,dapg,iril}", "--physics {auto,mjx,c}", "--finetune {low,both}",
                    "--low-reward {sparse,euclidean,elementwise}", "--low-reward-timing {step,segment_end}"):
        assert choices in proc.stdout, choices


# ----------------------------------------------------------------------------- checkpoints, load_policy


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
    try:
        deadline = time.time() + 120
        while not marker.exists():
            assert child.poll() is None, child.communicate()
            assert time.time() < deadline, "the child never reached the commit"
            time.sleep(0.2)
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=30)
    finally:
        if child.poll() is None:
            child.kill()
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


# ----------------------------------------------------------------------------------- files, video


def test_atomic_files_and_metrics(tmp_path):
    common.write_json(tmp_path / "a.json", {"x": np.float32(1.5), "y": jnp.arange(3), "p": tmp_path})
    assert json.loads((tmp_path / "a.json").read_text()) == {"x": 1.5, "y": [0, 1, 2], "p": str(tmp_path)}
    mask = os.umask(0)
    os.umask(mask)
    assert (tmp_path / "a.json").stat().st_mode & 0o777 == 0o666 & ~mask
    assert [p.name for p in tmp_path.iterdir()] == ["a.json"]  # no temporary left over
    path = tmp_path / "m.jsonl"
    for i in range(4):
        common.append_metrics(path, {"iteration": i, "v": float(i)})
    with open(path, "a") as f:
        f.write('{"iteration": 4, "v"')  # torn by a kill
    assert [r["iteration"] for r in common.read_metrics(path)] == [0, 1, 2, 3]
    common.truncate_metrics(path, 2, key="iteration")
    assert [r["iteration"] for r in common.read_metrics(path)] == [0, 1, 2]
    assert path.read_text().endswith("\n")


def test_video_skipped_in_one_line_without_gl(monkeypatch, tmp_path):
    monkeypatch.setattr(common, "find_gl_backend", lambda *a, **k: (None, "egl: no display; osmesa: missing"))
    lines = []
    assert rpl.record_video(np.zeros((3, G.STATE_SIZE)), tmp_path, None, log=lines.append) is None
    assert len(lines) == 1 and lines[0].startswith("video skipped") and "\n" not in lines[0]
    assert list(tmp_path.iterdir()) == []

    def broken(*args, **kwargs):
        raise RuntimeError("rendering with MUJOCO_GL=egl failed:\nSegmentation fault")

    monkeypatch.setattr(common, "find_gl_backend", lambda *a, **k: ("egl", ""))
    monkeypatch.setattr(common, "save_video", broken)
    lines.clear()
    assert rpl.record_video(np.zeros((3, G.STATE_SIZE)), tmp_path, None, log=lines.append) is None
    assert len(lines) == 1 and lines[0].startswith("video skipped") and "\n" not in lines[0]


def test_save_video_relative_path(tmp_path, monkeypatch):
    """The render child runs in the repository root: a relative output path must still land in our cwd."""
    backend, why = common.find_gl_backend()
    if backend is None:
        pytest.skip(f"no MuJoCo GL backend: {why}")
    monkeypatch.chdir(tmp_path)
    path = common.save_video(np.tile(G.INIT_QPOS, (3, 1)), Path("out") / "rollout", backend, size=(64, 48))
    assert path.parent == tmp_path / "out" and path.stat().st_size > 0


def test_render_child_imports_no_jax():
    # The video's child process starts without jax (rpl_jax's names load lazily, kitchen_model needs only mujoco).
    code = "import experiments.video, rpl_jax.kitchen_model, sys; print('jax' in sys.modules)"
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stdout.split()[-1] == "False", proc.stderr[-1000:]


def test_play_data_cache_generates_once(tmp_path, monkeypatch):
    from rpl_jax import play_generation

    calls = []
    src = synthetic_play_data(tmp_path / "src.npz", num=2, horizon=20)

    def fake_generate(num, seed, **kwargs):
        calls.append((num, seed))
        return play_data.load_play_data(src), {"kept": 2, "generated": 3}

    monkeypatch.setattr(play_generation, "generate_play_data", fake_generate)
    logs = []
    a, path_a = datasets.load_or_generate_play_data(None, 2, 7, tmp_path / "cache", log=logs.append)
    b, path_b = datasets.load_or_generate_play_data(None, 2, 7, tmp_path / "cache", log=logs.append)
    assert calls == [(2, 7)] and path_a == path_b and len(logs) == 1
    assert np.array_equal(a.states, b.states) and datasets.play_data_version(a) == datasets.play_data_version(b)
    assert [p.name for p in Path(path_a).parent.iterdir()] == [Path(path_a).name]


# ------------------------------------------------------------------------------- the RPL main job


def test_full_run_outputs(full_run):
    run_dir, summary, out = full_run["dir"], full_run["summary"], full_run["stdout"]
    rows = common.read_metrics(run_dir / "metrics.jsonl")
    assert [r["iteration"] for r in rows] == [0, 1, 2]
    assert "eval/mean_success" in rows[0] and "rrf/success" not in rows[0]  # the RIL policy's evaluation
    for r in rows[1:]:
        assert {"rrf/success", "rrf/step_completion", "npg/kl", "eval/mean_success",
                "eval/mean_step_completion"} <= set(r)
        assert all(np.isfinite(v) for v in r.values())
    png = (run_dir / "learning_curve.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    on_disk = json.loads((run_dir / "summary.json").read_text())
    assert on_disk["final_eval"] == summary["final_eval"] == {k: v for k, v in rows[-1].items()
                                                              if k.startswith("eval/")}
    assert on_disk["iterations"] == 2 and on_disk["goal"] == list(G.PAPER_GOAL_A) and on_disk["variant"] == "npg"
    assert json.loads((run_dir / "config.json").read_text())["fingerprint"] == on_disk["fingerprint"]
    assert sorted(p.name for p in (run_dir / "checkpoints").iterdir()) == [f"{1:012d}", f"{2:012d}"]
    # The video: written, or skipped with one line saying why.
    skipped = [line for line in out.splitlines() if line.startswith("video skipped")]
    if summary["video"] is None:
        assert len(skipped) == 1, out
    else:
        assert not skipped and Path(summary["video"]).stat().st_size > 0
        assert Path(summary["video"]).suffix in (".mp4", ".gif")
    # The RIL initialisation went to the cache.
    assert any((full_run["dir"].parent / "cache" / "ril").glob("*/checkpoints/*"))


def test_load_policy_of_a_run(full_run):
    params, meta = common.load_policy(full_run["dir"] / "checkpoints")
    assert meta["kind"] == "hierarchical" and isinstance(params, HierarchicalParams)
    assert isinstance(params.low, PolicyParams) and meta["iteration"] == 2
    assert params.low.config == PolicyConfig()
    # The same arrays as the policy inside the full training state of the newest checkpoint.
    raw = raw_train_state(full_run["dir"] / "checkpoints" / f"{2:012d}")
    assert named_leaves_equal(params, raw["rrf"]["params"])
    # And the RIL start differs from the fine-tuned low level (the run did train).
    ril, _ = common.load_policy(Path(meta["ril_init"]) / "checkpoints")
    assert tree_leaves_equal(ril.high, params.high)  # finetune="low"
    assert not tree_leaves_equal(ril.low.net, params.low.net)


def test_existing_run_is_never_overwritten(work, full_run):
    before = snapshot(full_run["dir"])
    proc, seconds = run_cli_subprocess("experiments.rpl", work["base"] + [f"--run-dir={full_run['dir']}"])
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "--resume" in lines[0] and "already has checkpoints" in lines[0], proc.stderr
    assert seconds < CLI_SECONDS
    assert snapshot(full_run["dir"]) == before


def test_resume_with_other_settings_is_refused(work, full_run, capsys):
    before = snapshot(full_run["dir"])
    compiles = _COMPILES[0]
    with pytest.raises(SystemExit) as err:
        rpl.cli(work["base"] + [f"--run-dir={full_run['dir']}", "--resume", "--delta=0.5"])
    assert err.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "other settings" in lines[0], lines
    assert _COMPILES[0] == compiles and snapshot(full_run["dir"]) == before


def test_stop_then_resume_is_bit_for_bit(full_run, resumed_run):
    after_stop, planted = resumed_run["after_stop"], resumed_run["planted"]
    assert after_stop["result"] == {"stopped_at": 1}
    assert after_stop["steps"] == [f"{1:012d}"]
    assert [r["iteration"] for r in after_stop["rows"]] == [0, 1]
    assert planted["newest_before_resume"] == f"{1:012d}"  # the planted temporary directory was ignored
    assert "resumed" in resumed_run["stdout"] and "at iteration 1" in resumed_run["stdout"]
    assert not planted["tmp"].exists()  # cleaned up by the resumed run's checkpoint manager
    full, resumed = full_run["dir"] / "checkpoints", resumed_run["dir"] / "checkpoints"
    assert sorted(p.name for p in resumed.iterdir()) == [f"{1:012d}", f"{2:012d}"]
    # The final policy, and the whole training state (values, PRNG key, iteration), bit for bit.
    a, meta_a = common.load_policy(full)
    b, meta_b = common.load_policy(resumed)
    assert meta_a["fingerprint"] == meta_b["fingerprint"]
    assert tree_leaves_equal(a, b)
    assert tree_leaves_equal(raw_train_state(full / f"{2:012d}"), raw_train_state(resumed / f"{2:012d}"))
    # Every metrics row (training, evaluations, the final one); the torn line is gone.
    assert metric_rows(resumed_run["dir"] / "metrics.jsonl") == metric_rows(full_run["dir"] / "metrics.jsonl")
    assert len((resumed_run["dir"] / "metrics.jsonl").read_text().splitlines()) == 3
    summary = json.loads((resumed_run["dir"] / "summary.json").read_text())
    assert summary["final_eval"] == full_run["summary"]["final_eval"] and summary["video"] is None


def test_c_physics_run_stops_and_resumes_bit_for_bit(work):
    # The CPU route of experiments.rpl: rollouts and evaluations in C MuJoCo, the update jitted. A run stopped
    # after one iteration (--physics c, one thread) and resumed (the default --physics auto, which is "c" on a CPU,
    # all cores) ends where the uninterrupted run (auto) ends.
    base = [a for a in work["base"] if a != "--physics=mjx"] + ["--no-video"]
    full_dir, part_dir = work["root"] / "c_full", work["root"] / "c_part"
    full, _, seconds = run_in_process(rpl.cli, base + [f"--run-dir={full_dir}"])
    print(f"C-physics run: {seconds:.0f}s")
    stopped, _, _ = run_in_process(rpl.cli, base + [f"--run-dir={part_dir}", "--stop-after=1", "--physics-threads=1",
                                                    "--physics=c"])
    assert stopped == {"stopped_at": 1}
    resumed, out, _ = run_in_process(rpl.cli, base + [f"--run-dir={part_dir}", "--resume"])
    assert "at iteration 1" in out
    assert full["physics"] == "c" and full["final_eval"] == resumed["final_eval"]
    assert tree_leaves_equal(common.load_policy(full_dir / "checkpoints")[0],
                             common.load_policy(part_dir / "checkpoints")[0])
    step = f"{2:012d}"
    assert tree_leaves_equal(raw_train_state(full_dir / "checkpoints" / step),
                             raw_train_state(part_dir / "checkpoints" / step))
    rows = metric_rows(full_dir / "metrics.jsonl")
    assert rows == metric_rows(part_dir / "metrics.jsonl")
    assert [r["iteration"] for r in rows] == [0, 1, 2] and rows[1]["npg/kl"] > 0.0
    assert "eval/mean_success" in rows[0] and "eval/mean_success" in rows[2]
    # The fine-tuned policy moved away from the RIL initialisation.
    ril = common.load_policy(Path(full["ril_init"]) / "checkpoints")[0]
    assert not tree_leaves_equal(ril.low, common.load_policy(full_dir / "checkpoints")[0].low)


# ------------------------------------------------------------------------------------------- Table 1


def test_make_evaluator_is_rollout_evaluate_for_both_policy_kinds():
    # The MJX evaluation of the drivers (`evaluation.make_evaluator`: metrics plus world 0's trajectory for the video)
    # on the toy env of the same protocol: its metrics are `rollout.evaluate`'s, for relay and flat policies.
    from test_rollout import ToyKitchen, toy_goal

    from rpl_jax import rollout

    env = ToyKitchen()
    goals = G.stack_goals([toy_goal(np.full(9, 0.2)), toy_goal(np.full(9, -0.3))])
    key = jax.random.PRNGKey(4)
    for hierarchical in (True, False):
        small = PolicyConfig(hidden=(8,))
        params = (init_hierarchical if hierarchical else init_policy)(jax.random.PRNGKey(1), small)
        fn = evaluation.make_evaluator(env, 3, 12, 5, hierarchical)
        assert evaluation.make_evaluator(env, 3, 12, 5, hierarchical) is fn  # memoised: one program per shape
        metrics, states = fn(params, key, goals)
        want = jax.jit(lambda p, k, g: rollout.evaluate(env, p, k, g, 3, 12, hierarchical, high_period=5))(
            params, key, goals)
        assert metrics.keys() == want.keys()
        for k in want:
            np.testing.assert_allclose(metrics[k], want[k], atol=1e-6, err_msg=k)
        assert states.shape == (13, goals.state.shape[1])


def test_imitation_window_sets_the_relay_high_period(work, tmp_path, monkeypatch):
    # The W_l ablation: RIL relabelled with W_l = 15 is evaluated with H = W_l unless --high-period says otherwise.
    periods = []
    evaluate_policy = imitation.evaluate_policy

    def spy(*args):
        periods.append(args[-1])
        return evaluate_policy(*args)

    monkeypatch.setattr(imitation, "evaluate_policy", spy)
    base = ["--preset", "tiny", f"--data.dataset={work['dataset']}", f"--data.cache-dir={work['cache']}",
            f"--env.episode-length={STEPS}", "--steps=5", "--chunk-steps=5", "--no-progress", "--methods", "ril",
            "--eval-physics=c", "--data.w-low=15", "--eval-rollouts=1"]
    for extra, expected in (([], 15), (["--high-period=20"], 20)):
        out = tmp_path / str(expected)
        report, _, _ = run_in_process(imitation.cli, base + extra + [f"--out-dir={out}", f"--run-dir={out / 'r'}"])
        assert periods[-1] == expected and report["info"]["high_period"] == expected
        assert f"W_l 15, relay policies' high-level period {expected}" in (out / "table1.md").read_text()


def test_evaluate_checkpoint_in_c_mujoco(full_run, tmp_path):
    """experiments.evaluate from the RPL run's checkpoint alone (goal, data and env from its meta), in C MuJoCo:
    two start-noise levels x two seeds, repeatable, and each (level, seed) is `imitation.evaluate_policy` with
    that seed's key."""
    out = tmp_path / "ev.json"
    args = [str(full_run["dir"] / "checkpoints"), "--physics=c", "--eval-rollouts=2", "--seeds=2",
            f"--num-steps={STEPS}", "--reset-noise", "0", "0.1", "--seed=5"]
    result, stdout, _ = run_in_process(evaluate.cli, args + [f"--out={out}"])
    assert json.loads(out.read_text())["rows"] == result["rows"] and "reset noise 0.1 rad" in stdout
    assert result["goal"] == list(G.PAPER_GOAL_A) and result["iteration"] == 2 and result["physics"] == "c"
    assert result["high_period"] == 30  # the run's (rrf.high_period in the checkpoint's config)
    assert [r["reset_noise"] for r in result["rows"]] == [0.0, 0.1]
    assert [[s["seed"] for s in r["per_seed"]] for r in result["rows"]] == [[5, 6], [5, 6]]

    def numbers(res):
        return [(s["success"], s["step_completion"]) for r in res["rows"] for s in r["per_seed"]]

    again, _, _ = run_in_process(evaluate.cli, args)
    assert numbers(again) == numbers(result)
    params, meta = common.load_policy(full_run["dir"] / "checkpoints")
    play = play_data.load_play_data(meta["config"]["data"]["dataset"])
    goals = datasets.make_goals([G.PAPER_GOAL_A], play, "play")
    for row in result["rows"]:
        env = common.kitchen_env(dataclasses.replace(evaluate.run_env_config(meta), episode_length=STEPS,
                                                     reset_noise=row["reset_noise"]))
        for s, got in enumerate(row["per_seed"]):
            ev = imitation.evaluate_policy(env, params, jax.random.fold_in(jax.random.PRNGKey(5), s), goals, 2, "c")
            assert got["success"] == 100.0 * float(ev["eval/mean_success"])
            assert got["step_completion"] == float(ev["eval/mean_step_completion"])
    # --high-period overrides the run's H (as a W_l-ablation checkpoint stores its own).
    h10, _, _ = run_in_process(evaluate.cli, args[:4] + ["--seeds=1", f"--num-steps={STEPS}", "--seed=5",
                                                         "--high-period=10"])
    env = common.kitchen_env(dataclasses.replace(evaluate.run_env_config(meta), episode_length=STEPS))
    ev = imitation.evaluate_policy(env, params, jax.random.fold_in(jax.random.PRNGKey(5), 0), goals, 2, "c", 10)
    assert h10["high_period"] == 10
    assert h10["rows"][0]["per_seed"][0]["step_completion"] == float(ev["eval/mean_step_completion"])
    # --physics reference: the same policy acting in gymnasium-robotics' FrankaKitchen-v1 itself (the transfer
    # check), scored by the same judge with the same seeds.
    pytest.importorskip("gymnasium_robotics")
    ref, stdout, _ = run_in_process(evaluate.cli, args[:1] + ["--physics=reference", "--eval-rollouts=2", "--seeds=1",
                                                             f"--num-steps={STEPS}", "--seed=5"])
    assert ref["physics"] == "reference" and "reference physics" in stdout
    ev = imitation.evaluate_policy(env, params, jax.random.fold_in(jax.random.PRNGKey(5), 0), goals, 2, "reference")
    assert ref["rows"][0]["per_seed"][0]["step_completion"] == float(ev["eval/mean_step_completion"])


def test_evaluate_nearest_neighbour_in_c_mujoco(work):
    """`nearest` replays the demo whose end state is nearest the goal, open loop: in C MuJoCo the same numbers
    as stepping that demo's actions by hand in as many worlds (same seed, same noise), and repeatable."""
    args = ["nearest", "--goal=microwave,kettle,light,slider", f"--dataset={work['dataset']}", "--physics=c",
            "--eval-rollouts=2", "--seeds=1", f"--num-steps={STEPS}", "--reset-noise", "0.05"]
    result, stdout, _ = run_in_process(evaluate.cli, args)
    assert "nearest neighbour (demo" in stdout and result["iteration"] is None
    play = play_data.load_play_data(work["dataset"])
    relay = make_relay_data(play.states, play.actions, play.lengths, w_low=30, w_high=260)
    goals = datasets.make_goals([G.PAPER_GOAL_A], play, "play")
    actions, demo = BL.nearest_neighbour_actions(relay, jax.tree.map(lambda x: x[0], goals))
    assert result["demo"] == int(demo)
    env = common.kitchen_env(dataclasses.replace(evaluate.run_env_config({}), episode_length=STEPS, reset_noise=0.05))
    seed = int(jax.random.randint(jax.random.fold_in(jax.random.PRNGKey(0), 0), (), 0, 2**31 - 1))
    ev = c_rollout.evaluate_c(c_rollout.replay_act, np.asarray(actions), env, goals, 2, STEPS, seed=seed,
                              score=evaluation.c_scorer(env))
    got = result["rows"][0]["per_seed"][0]
    assert got["success"] == 100.0 * float(ev["eval/mean_success"])
    assert got["step_completion"] == float(ev["eval/mean_step_completion"])
    again, _, _ = run_in_process(evaluate.cli, args)
    assert again["rows"][0]["per_seed"][0]["step_completion"] == got["step_completion"]


def test_replay_act_steps_through_the_actions_then_zeros():
    actions = np.arange(6, dtype=np.float32).reshape(3, 2)
    states, subgoals = np.zeros((4, 30)), np.ones((4, 30))
    a, sg = c_rollout.replay_act(actions, states, None, 1, subgoals)
    np.testing.assert_array_equal(a, np.broadcast_to([2.0, 3.0], (4, 2)))
    assert sg is subgoals
    np.testing.assert_array_equal(c_rollout.replay_act(actions, states, None, 3, subgoals)[0], np.zeros((4, 2)))


@pytest.mark.parametrize("args, expected", [
    (["--physics=gpu"], ("--physics", "auto", "mjx", "c")),
    (["--reset-noise", "-0.1"], ("--reset-noise", ">= 0")),
    (["--seeds=0"], ("--seeds", ">= 1")),
    (["--high-period=-1"], ("--high-period", ">= 0")),
    (["--goal=kettle,bogus"], ("bogus", "kettle")),
    (["--out=."], ("--out", "folder")),
])
def test_evaluate_bad_input_fails_fast_in_one_line(full_run, args, expected, capsys, monkeypatch):
    monkeypatch.setattr(evaluate, "main", lambda config: pytest.fail(f"{args} reached main"))
    compiles = _COMPILES[0]
    with pytest.raises(SystemExit) as err:
        evaluate.cli([str(full_run["dir"] / "checkpoints")] + args)
    one_error_line(err, capsys, *expected)
    assert _COMPILES[0] == compiles


def test_evaluate_nearest_needs_a_goal_one_line(capsys):
    with pytest.raises(SystemExit) as err:
        evaluate.cli(["nearest"])
    one_error_line(err, capsys, "--goal")


def test_evaluate_missing_checkpoint_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit) as err:
        evaluate.cli([str(tmp_path / "nothing")])
    one_error_line(err, capsys, "neither a checkpoint")


def test_imitation_table(imitation_run):
    out_dir, report = imitation_run["out_dir"], imitation_run["report"]
    table = (out_dir / "table1.md").read_text()
    for name in imitation.METHOD_NAMES.values():
        assert name in table
    for paper in imitation.PAPER_TABLE1.values():
        assert f"paper {paper['success']}" in table
        assert f"paper {paper['step_completion']} +- {paper['step_completion_std']}" in table
    on_disk = json.loads((out_dir / "table1.json").read_text())
    assert on_disk["paper"] == imitation.PAPER_TABLE1
    assert list(on_disk["ours"]) == list(imitation.METHODS)
    for method in imitation.METHODS:
        ours = on_disk["ours"][method]
        assert 0.0 <= ours["success"] <= 100.0 and 0.0 <= ours["step_completion"] <= 4.0
        assert on_disk["per_goal"][method].keys() == {"microwave,kettle,light switch,slide cabinet"}
        params, meta = common.load_policy(imitation_run["run_dir"] / method / "checkpoints")
        assert meta["method"] == method
        assert meta["kind"] == ("hierarchical" if method == "ril" else "flat")
    assert on_disk["info"]["eval_rollouts"] == 2 and on_disk["info"]["episode_length"] == STEPS
    # The CPU route: the evaluation in C MuJoCo on the host, said so in the table.
    assert on_disk["info"]["eval_physics"] == "c" and on_disk["info"]["goal_state"] == "play"
    assert "C MuJoCo" in table
    assert report["ours"].keys() == on_disk["ours"].keys()
    # A second run into the same run directory is refused; nothing is touched.
    before = snapshot(imitation_run["run_dir"])
    with pytest.raises(SystemExit) as err, contextlib.redirect_stderr(io.StringIO()) as errbuf:
        imitation.cli(imitation_run["args"])
    assert err.value.code == 2 and "--run-dir" in errbuf.getvalue()
    assert snapshot(imitation_run["run_dir"]) == before


@pytest.mark.slow
def test_kill9_then_resume_in_fresh_processes(work, full_run):
    """`python -m experiments.rpl` killed with SIGKILL after its first checkpoint, then `--resume` in a fresh
    process: the same final training state and metrics rows as the uninterrupted run. (The CI test above
    covers the same code path in process; this adds real kills and process boundaries. With conftest.py's
    persistent compilation cache the two processes load the programs full_run compiled.)"""
    run_dir = work["root"] / "killed"
    args = work["base"] + [f"--run-dir={run_dir}", "--no-video"]
    env = dict(os.environ)
    t0 = time.time()
    child = subprocess.Popen([sys.executable, "-m", "experiments.rpl", *args], cwd=REPO, env=env,
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        while not (run_dir / "checkpoints" / f"{1:012d}").exists():
            assert child.poll() is None, child.communicate()[1][-3000:]
            assert time.time() - t0 < 600
            time.sleep(0.05)
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=60)
    finally:
        if child.poll() is None:
            child.kill()
    killed_after = time.time() - t0
    proc, seconds = run_cli_subprocess("experiments.rpl", args + ["--resume"])
    print(f"killed after {killed_after:.0f}s; resume in a fresh process {seconds:.0f}s")
    assert proc.returncode == 0, proc.stderr[-3000:]
    full, killed = full_run["dir"] / "checkpoints", run_dir / "checkpoints"
    assert tree_leaves_equal(raw_train_state(full / f"{2:012d}"), raw_train_state(killed / f"{2:012d}"))
    assert metric_rows(run_dir / "metrics.jsonl") == metric_rows(full_run["dir"] / "metrics.jsonl")


def test_play_physics_choice_and_mjx_route(tmp_path, monkeypatch):
    """`--data.physics`: bad names fail in one line naming the choices; "auto" is C MuJoCo on a CPU; "mjx" makes
    play closed loop in KitchenEnv and then gates it by replay, cached apart from the C-made play."""
    from experiments.datasets import DataConfig
    from rpl_jax import play_generation, scripted_mjx

    with pytest.raises(ValueError, match=r"--data.physics must be one of \['auto', 'c', 'mjx'\]"):
        DataConfig(physics="gpu")
    assert datasets.resolve_play_physics("auto") == "c"  # the tests run on CPU
    src = play_data.load_play_data(synthetic_play_data(tmp_path / "src.npz", num=3, horizon=20))
    calls = []

    def fake_mjx(env, fns, num, seed, log=print, **kwargs):
        calls.append(("generate", num, seed))
        return src, {"kept": 3, "generated": 3}

    def fake_gate(replay, data, seed=0):
        calls.append(("gate", seed))
        kept = np.array([True, False, True])
        return play_data.PlayData(states=data.states[kept], actions=data.actions[kept], lengths=data.lengths[kept],
                                  sequences=[q for q, k in zip(data.sequences, kept) if k],
                                  generator=data.generator, seed=data.seed), kept

    monkeypatch.setattr(scripted_mjx, "generate_play_data_mjx", fake_mjx)
    monkeypatch.setattr(play_generation, "mjx_gated", fake_gate)
    # No model build needed here: the env only has to be something the drivers can wrap (vmap, jit) lazily.
    monkeypatch.setattr("rpl_jax.env_mjx.KitchenEnv",
                        lambda *a, **k: SimpleNamespace(reset=lambda key: key, step=lambda s, a: s))
    logs = []
    data, path = datasets.load_or_generate_play_data(None, 3, 5, tmp_path / "cache", log=logs.append, physics="mjx")
    assert calls == [("generate", 3, 5), ("gate", 6)] and data.num == 2
    assert "-mjx-seed5-num3" in Path(path).name and "2 after the KitchenEnv replay gate" in logs[-1]
    assert datasets.play_data_cache_path(3, 5, tmp_path / "cache", "c") != Path(path)


def test_ril_cache_entry_appears_whole_and_a_concurrent_winner_is_kept(tmp_path, monkeypatch):
    # Runs started together all miss the RIL cache; each trains into its own staging folder and the first to
    # finish publishes (an orbax folder shared by two writers crashed both, 2026-12-13 on the GPU).
    synthetic_play_data(tmp_path / "play.npz", num=3, horizon=40)
    relay, _, _, _ = datasets.load_relay_data(datasets.DataConfig(dataset=str(tmp_path / "play.npz"),
                                                                    cache_dir=str(tmp_path / "c")), log=lambda *_: None)
    config = dataclasses.replace(rpl.PRESETS["tiny"], ril_steps=4, ril_chunk_steps=2, progress=False,
                                 data=datasets.DataConfig(cache_dir=str(tmp_path / "cache")))
    logs = []
    params, where = training.ril_initialisation(config, relay, "v1", log=logs.append)
    cache = Path(where)
    assert common.checkpoint_meta(cache / "checkpoints") is not None
    assert [p.name for p in cache.parent.iterdir()] == [cache.name]  # no staging folder left
    again, _ = training.ril_initialisation(config, relay, "v1", log=logs.append)
    assert "from the cache" in logs[-1]
    jax.tree.map(np.testing.assert_array_equal, params, again)

    # Another process publishes the same entry while this one trains: its entry is kept, ours dropped.
    real = training.train_imitation

    def racing(*args, run_dir, **kw):
        out = real(*args, run_dir=run_dir, **kw)
        shutil.copytree(run_dir, Path(run_dir).parent / Path(run_dir).name[1:].rsplit(".", 2)[0])
        return out

    monkeypatch.setattr(training, "train_imitation", racing)
    seed1 = dataclasses.replace(config, seed=1)
    _, where1 = training.ril_initialisation(seed1, relay, "v1", log=logs.append)
    assert "another run cached the same RIL first" in logs[-1]
    assert sorted(p.name for p in cache.parent.iterdir()) == sorted([cache.name, Path(where1).name])

    # A folder left by a killed run (no complete checkpoint) is replaced.
    monkeypatch.setattr(training, "train_imitation", real)
    seed2 = dataclasses.replace(config, seed=2)
    key = common.config_hash(seed2.ril, seed2.policy, seed2.data.w_low, seed2.data.w_high, seed2.ril_steps,
                             seed2.ril_chunk_steps, seed2.seed)
    stale = cache.parent / f"v1-{key}"
    (stale / "checkpoints" / "000000000002.orbax-checkpoint-tmp").mkdir(parents=True)
    # So are the staging folders of killed runs (a pid no process has); a live process's staging folder is kept.
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (cache.parent / f".v1-{key}.{dead.pid}.0123abcd" / "checkpoints").mkdir(parents=True)
    live = cache.parent / f".v1-{key}.{os.getppid()}.4567cdef"
    live.mkdir()
    _, where2 = training.ril_initialisation(seed2, relay, "v1", log=logs.append)
    assert Path(where2) == stale and common.checkpoint_meta(stale / "checkpoints") is not None
    assert [p for p in cache.parent.iterdir() if p.name.startswith(".")] == [live]


def test_git_commit_is_read_once_per_process(monkeypatch):
    """A run that outlasts a commit reports the commit it started from (the drivers ask at start)."""
    from experiments import common

    common.git_commit.cache_clear()
    try:
        monkeypatch.setenv("RPL_COMMIT", "aaa1111")
        assert common.git_commit() == "aaa1111"
        monkeypatch.setenv("RPL_COMMIT", "bbb2222")
        assert common.git_commit() == "aaa1111"
    finally:
        common.git_commit.cache_clear()


def test_stock_scene_play_is_made_in_c_on_the_stock_model(tmp_path, monkeypatch):
    """--data.scene stock: generated play comes from the C generator on the stock model, under its own cache key."""
    import rpl_jax.play_generation as generation

    calls = []

    def fake_generate(num, seed, physics, verify_mjx=False, log=None, scene="edited", mjx=None):
        calls.append((physics, verify_mjx, scene, mjx))
        return generation.generate_play_data(1, seed, max_tries=1)[0], {"kept": 1, "generated": 1}

    monkeypatch.setattr(generation, "generate", fake_generate)
    _, path = datasets.load_or_generate_play_data(None, 1, 0, tmp_path, log=lambda *_: None, physics="mjx",
                                                scene="stock")
    assert calls == [("c", False, "stock", None)]
    assert path.endswith("-stock-seed0-num1.npz") and path != str(datasets.play_data_cache_path(1, 0, tmp_path, "c"))


def test_render_child_dies_with_its_driver(tmp_path):
    """The render child is started with `video._die_with_parent`: a driver killed with -9 takes it along."""
    import signal
    import time

    code = ("import subprocess, sys, time\nfrom experiments import video\n"
            "p = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)'], "
            "preexec_fn=video._die_with_parent)\nprint(p.pid, flush=True)\ntime.sleep(60)\n")
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True,
                              cwd=Path(__file__).resolve().parents[1])
    child = int(parent.stdout.readline())
    os.kill(parent.pid, signal.SIGKILL)
    parent.wait()
    for _ in range(100):
        try:
            os.kill(child, 0)
        except ProcessLookupError:
            break
        if Path(f"/proc/{child}/stat").exists() and Path(f"/proc/{child}/stat").read_text().split()[2] == "Z":
            break  # exited, not yet reaped by init
        time.sleep(0.1)
    else:
        os.kill(child, signal.SIGKILL)
        raise AssertionError("the render child outlived its killed parent")
