"""Kill -9 trials of `python -m experiments.rpl`: does `--resume` after a kill at any moment end where an
uninterrupted run ends, with no process and no temporary file left behind?

    python -m benchmarks.kill_trials --trials 24 --seed 0 --out results/robustness/kill_trials.json

The runs execute a snapshot of the committed tree (`git archive HEAD` of experiments/ and rpl_jax/ in the working
folder; `--code worktree` runs the working tree instead), so that edits made in the checkout while the trials run
do not change the code under test, and the report names the commit that ran.

Each trial starts a tiny run (C MuJoCo physics, 4-element goal, 40-step episodes, 2 rollouts, `--iterations 8`,
checkpoints every 1 or 2 iterations, evaluations every 4, a synthetic play-data file) in a process group of its
own, sends SIGKILL to the driver at a seeded random moment, and then runs `--resume` to completion (a fresh start
without it when the kill came before the first checkpoint: the driver then refuses --resume in one line). The
moments (`plan`): mostly uniform random times over an uninterrupted run's wall time, and kills on events the
harness watches for (polling every 2 ms): right after the metrics.jsonl row of iteration k (k = 8: right after the
last iteration), while a checkpoint is in orbax's temporary directory, once the final checkpoint is committed (and
once its SHA256SUMS is written) but before summary.json, once learning_curve.png is written, while any atomic write's
`.*.tmp` file exists, once summary.json exists (the resume of a finished run), during the RIL training into an
empty cache, while the video's render child runs (`--video`), and twice in one trial (the resume killed too).

Checked per trial, against an uninterrupted run of the same settings (one per `--checkpoint-every`):
- every metrics.jsonl row, field by field, bit for bit (`time_per_iteration` aside: wall-clock), and no torn line;
- summary.json and config.json equal after leaving out what names the run or its timing: `seconds`, `command`,
  `config.run_dir` and `config.resume`, the run directory in paths (learning_curve, video), `time_per_iteration`
  in `last_train_metrics`, and the minutes in the text lines of `summary` (where the driver writes them); the
  video's path is only required to exist when the run makes one;
- the final checkpoints: the same steps, and the newest's policy arrays bit for bit;
- no process of the run's process group alive once its driver is dead (render or GL-probe children), both after the
  kill and after the completing run;
- nothing temporary left once the run is complete: `*.tmp` files and `*.orbax-checkpoint-tmp*` directories in the run
  directory, staging folders (`.<entry>.<pid>.<id>`) in the cache's ril/ folder, and whatever the runs left in their
  own TMPDIR (the video's temporary qpos folders); and the run directory's lock is free.

Prints a table and writes a JSON (`--out`) of every trial. Cost: ~1-2 minutes a trial on a 2-core CPU.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import random
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("JAX_PLATFORMS", "cpu")  # the harness reads the checkpoints back with JAX, on the CPU
REPO = Path(__file__).resolve().parents[1]
CODE = {"dir": REPO}  # where the runs execute: REPO, or a snapshot of a commit (`snapshot`)
POLL = 0.002
VOLATILE_ROW = ("time_per_iteration",)
VOLATILE_SUMMARY = ("seconds", "command")
VOLATILE_CONFIG = ("run_dir", "resume")
EVENTS = ("iteration", "checkpoint_tmp", "final_checkpoint", "final_checksums", "learning_curve", "tmp_file",
          "summary", "ril_training", "render", "double")


# ----------------------------------------------------------------------------------------------- the runs


def run_flags(work: Path, iterations: int, checkpoint_every: int, video: bool, cache: Path | None = None) -> list[str]:
    """The tiny experiments.rpl settings of every trial (no --run-dir)."""
    # Every size given (not the preset's defaults, which may change), on top of the tiny preset.
    return ["--preset", "tiny", "--goal=microwave,kettle,light,slider", f"--data.dataset={work / 'play.npz'}",
            f"--data.cache-dir={cache or work / 'cache'}", "--num-steps=40", "--env.episode-length=40",
            "--ril-steps=20", "--ril-chunk-steps=20", f"--iterations={iterations}",
            f"--checkpoint-every={checkpoint_every}", "--iters-per-chunk=1", "--keep-checkpoints=3",
            "--num-rollouts=2", "--eval-every=4", "--eval-rollouts=2", "--seed=3",
            "--no-progress", "--physics=c", "--video" if video else "--no-video"]


def child_env(work: Path, tmpdir: Path) -> dict:
    """The environment of every run: CPU JAX, XLA's CPU fusion emitters off, one persistent compilation cache for
    all runs (so a trial with an empty RIL cache still loads its compiled programs), and a TMPDIR of the run's own
    (what it leaves there is counted)."""
    tmpdir.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, JAX_PLATFORMS="cpu", TMPDIR=str(tmpdir),
               JAX_COMPILATION_CACHE_DIR=str(work / "jax_cache"), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    flags = env.get("XLA_FLAGS", "")
    if "--xla_cpu_use_fusion_emitters" not in flags:
        env["XLA_FLAGS"] = (flags + " --xla_cpu_use_fusion_emitters=false").strip()
    return env


def start(flags: list[str], run_dir: Path, env: dict, log: Path, resume: bool = False) -> subprocess.Popen:
    """`python -m experiments.rpl` in a new session (its own process group, id = its pid)."""
    cmd = [sys.executable, "-m", "experiments.rpl", *flags, f"--run-dir={run_dir}"] + (["--resume"] if resume else [])
    with open(log, "ab") as f:
        f.write(f"$ {' '.join(cmd)}\n".encode())
        return subprocess.Popen(cmd, cwd=CODE["dir"], env=env, stdout=f, stderr=subprocess.STDOUT,
                                start_new_session=True)


def group_members(pgid: int) -> list[dict]:
    """Live processes of process group `pgid` (from /proc): [{"pid", "cmd"}]."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            fields = stat[stat.rindex(")") + 2:].split()
            if int(fields[2]) != pgid or fields[0] == "Z":
                continue
            cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
        except (OSError, ValueError, IndexError):
            continue
        out.append({"pid": int(entry.name), "cmd": cmd[:200]})
    return out


def reap_group(pgid: int, wait: float) -> dict:
    """After a run's driver ended: the processes of its group still alive, how many of them ended on their own
    within `wait` seconds, and the rest killed (so that no trial disturbs the next)."""
    survivors = group_members(pgid)
    if not survivors:
        return {"survivors": [], "ended_by_themselves_s": None}
    t0 = time.time()
    while group_members(pgid) and time.time() - t0 < wait:
        time.sleep(0.1)
    left = group_members(pgid)
    if left:
        try:
            os.killpg(pgid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        time.sleep(0.2)
    return {"survivors": survivors, "ended_by_themselves_s": None if left else round(time.time() - t0, 2),
            "killed_after_wait": [p["pid"] for p in left]}


def run_to_end(flags: list[str], run_dir: Path, env: dict, log: Path, resume: bool, timeout: float = 900) -> dict:
    """A run to its end: {"rc", "seconds", "tail" (its last output lines), "group" (reap_group)}."""
    t0 = time.time()
    offset = log.stat().st_size if log.exists() else 0
    proc = start(flags, run_dir, env, log, resume)
    try:
        rc = proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        rc = proc.wait()
    seconds = time.time() - t0
    with open(log, "rb") as f:
        f.seek(offset)
        tail = f.read().decode(errors="replace").strip().splitlines()[-6:]
    return {"rc": rc, "seconds": round(seconds, 2), "tail": tail, "group": reap_group(proc.pid, 60.0)}


# ------------------------------------------------------------------------------------------- kill moments


def _metrics_last_iteration(run_dir: Path) -> int | None:
    try:
        text = (run_dir / "metrics.jsonl").read_bytes()
    except OSError:
        return None
    last = None
    for line in text.splitlines():
        try:
            last = max(last or 0, int(json.loads(line)["iteration"]))
        except (ValueError, KeyError, TypeError):
            continue
    return last


def _ckpt_names(run_dir: Path) -> list[str]:
    try:
        return sorted(p.name for p in (run_dir / "checkpoints").iterdir())
    except OSError:
        return []


def _tmp_files(run_dir: Path) -> list[str]:
    """The `*.tmp` files of atomic writes (rpl_jax.files) under `run_dir`, orbax's temporary checkpoints left out."""
    found = []
    for dirpath, dirnames, filenames in os.walk(run_dir):
        dirnames[:] = [d for d in dirnames if ".orbax-checkpoint-tmp" not in d]
        found += [os.path.join(dirpath, n) for n in filenames if n.endswith(".tmp")]
    return found


class Trigger:
    """When to kill: `plan` {"event": "time", "at": seconds} or {"event": EVENTS[i], ...} (a plan's "then", another
    such plan, kills the run that continues it too); `fired(...)` says whether the moment has come for a run
    started at t0 (polled every POLL seconds)."""

    def __init__(self, plan: dict, run_dir: Path, cache: Path, iterations: int):
        self.plan, self.run_dir, self.cache, self.iterations = plan, run_dir, cache, iterations
        self.seen_tmp: set[str] = set()
        self.note = ""

    def fired(self, t0: float, pid: int) -> bool:
        p, run = self.plan, self.run_dir
        event = p["event"]
        if event in ("time", "double"):
            return time.time() - t0 >= p["at"]
        if event == "iteration":
            last = _metrics_last_iteration(run)
            return last is not None and last >= p["k"]
        if event == "checkpoint_tmp":
            for name in _ckpt_names(run):
                if ".orbax-checkpoint-tmp" in name and name not in self.seen_tmp:
                    self.seen_tmp.add(name)
                    if len(self.seen_tmp) >= p["n"]:
                        self.note = name
                        return True
            return False
        final = run / "checkpoints" / f"{self.iterations:012d}"
        summary = (run / "summary.json").exists()
        if event == "final_checkpoint":
            return final.is_dir() and not summary
        if event == "final_checksums":
            return (final / "SHA256SUMS").exists() and not summary
        if event == "learning_curve":
            return (run / "learning_curve.png").exists() and not summary
        if event == "summary":
            return summary
        if event == "tmp_file":
            found = _tmp_files(run)
            if found:
                self.note = os.path.relpath(found[0], run)
            return bool(found)
        if event == "ril_training":
            ril = self.cache / "ril"
            staging = [d for d in ril.iterdir() if d.name.startswith(".")] if ril.is_dir() else []
            if any((d / "metrics.jsonl").exists() for d in staging):
                self.note = staging[0].name
                return True
            return False
        if event == "render":
            found = [m for m in group_members(pid) if "experiments.video" in m["cmd"]]
            if found:
                self.note = found[0]["cmd"][:80]
            return bool(found)
        raise ValueError(f"unknown event {event!r}")


def state_of(run_dir: Path) -> dict:
    """What the run directory holds at the kill: the last metrics row, the checkpoint folders, summary.json."""
    return {"last_row": _metrics_last_iteration(run_dir), "checkpoints": _ckpt_names(run_dir),
            "summary": (run_dir / "summary.json").exists(), "tmp_files": [os.path.relpath(p, run_dir)
                                                                         for p in _tmp_files(run_dir)]}


def killed_run(flags: list[str], run_dir: Path, env: dict, log: Path, trigger: Trigger, resume: bool,
               timeout: float = 900) -> dict:
    """Start a run and SIGKILL its driver (the group's leader only: its children are checked, not killed) at the
    trigger's moment; {"killed", "at_s", "state", "group", "note"}."""
    proc = start(flags, run_dir, env, log, resume)
    t0 = time.time()
    killed = False
    while proc.poll() is None:
        if trigger.fired(t0, proc.pid):
            os.kill(proc.pid, signal.SIGKILL)
            killed = True
            break
        if time.time() - t0 > timeout:
            break
        time.sleep(POLL)
    at = time.time() - t0
    state = state_of(run_dir)
    proc.wait()
    return {"killed": killed, "at_s": round(at, 3), "rc": proc.returncode, "state": state,
            "group": reap_group(proc.pid, 60.0), "note": trigger.note}


# -------------------------------------------------------------------------------------------- comparison


def _normalised(obj: Any, run_dir: Path, cache: Path) -> Any:
    """JSON with the run directory and the cache in paths replaced by placeholders."""
    text = json.dumps(obj, sort_keys=True)
    text = text.replace(str(run_dir), "<run>").replace(str(cache), "<cache>")
    return json.loads(text)


def comparable_summary(path: Path, run_dir: Path, cache: Path) -> dict:
    s = _normalised(json.loads(path.read_text()), run_dir, cache)
    for k in VOLATILE_SUMMARY:
        s.pop(k, None)
    s["video"] = None  # checked on its own: it exists when the run makes one
    for k in VOLATILE_CONFIG + ("video",):
        s.get("config", {}).pop(k, None)
    for k in VOLATILE_ROW:
        (s.get("last_train_metrics") or {}).pop(k, None)
    if isinstance(s.get("summary"), list):  # the closing text lines: their minutes are wall-clock
        s["summary"] = [re.sub(r"[0-9.]+ min\b", "<min> min", line) for line in s["summary"]]
    return s


def comparable_config(path: Path, run_dir: Path, cache: Path) -> dict:
    c = _normalised(json.loads(path.read_text()), run_dir, cache)
    c.pop("command", None)
    for k in VOLATILE_CONFIG + ("video",):
        c.get("config", {}).pop(k, None)
    return c


def metrics_rows(path: Path) -> tuple[list[dict], int]:
    """(rows without their volatile fields, lines that do not parse)."""
    rows, torn = [], 0
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            torn += 1
            continue
        rows.append({k: v for k, v in row.items() if k not in VOLATILE_ROW})
    return rows, torn


def policy_arrays(run_dir: Path) -> tuple[int, list]:
    import jax
    import numpy as np

    from experiments import common

    params, meta = common.load_policy(run_dir / "checkpoints")
    return meta.get("iteration"), [np.asarray(x) for x in jax.tree.leaves(jax.device_get(params))]


def compare_with(ref: dict, run_dir: Path, cache: Path, video: bool) -> dict:
    """Per check: None when it holds, else what differs."""
    import numpy as np

    out: dict[str, Any] = {}
    rows, torn = metrics_rows(run_dir / "metrics.jsonl")
    diff = None
    if torn:
        diff = f"{torn} torn line(s)"
    elif len(rows) != len(ref["rows"]):
        diff = f"{len(rows)} rows, reference {len(ref['rows'])}"
    else:
        for i, (a, b) in enumerate(zip(rows, ref["rows"])):
            if a != b:
                keys = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
                diff = f"row {i} (iteration {b.get('iteration')}) differs in {keys[:5]}"
                break
    out["metrics"] = diff
    summary = run_dir / "summary.json"
    if not summary.exists():
        out["summary"] = "no summary.json"
    else:
        s = comparable_summary(summary, run_dir, cache)
        keys = sorted(k for k in set(s) | set(ref["summary"]) if s.get(k) != ref["summary"].get(k))
        out["summary"] = f"differs in {keys}" if keys else None
        made = json.loads(summary.read_text()).get("video")
        if video and not (made and Path(made).exists()):
            out["summary"] = (out["summary"] or "") + f" video {made!r} missing"
    c = comparable_config(run_dir / "config.json", run_dir, cache)
    keys = sorted(k for k in set(c) | set(ref["config"]) if c.get(k) != ref["config"].get(k))
    out["config"] = f"differs in {keys}" if keys else None
    steps = sorted(n for n in _ckpt_names(run_dir) if n.isdigit())
    out["checkpoints"] = None if steps == ref["steps"] else f"steps {steps}, reference {ref['steps']}"
    step, arrays = policy_arrays(run_dir)
    same = step == ref["policy_step"] and len(arrays) == len(ref["policy"]) and all(
        a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b, equal_nan=True)
        for a, b in zip(arrays, ref["policy"]))
    out["policy"] = None if same else f"newest policy (iteration {step}) differs from the reference's"
    return out


def leftovers(run_dir: Path, cache: Path, tmpdirs: list[Path]) -> dict:
    """Temporary files and folders left once the run is complete, and the lock's holder."""
    from experiments import common

    in_run = []
    for dirpath, dirnames, filenames in os.walk(run_dir):
        for name in dirnames + filenames:
            if name.endswith(".tmp") or ".orbax-checkpoint-tmp" in name or name.endswith(".damaged"):
                in_run.append(os.path.relpath(os.path.join(dirpath, name), run_dir))
    ril = cache / "ril"
    staging = sorted(d.name for d in ril.iterdir() if d.name.startswith(".")) if ril.is_dir() else []
    in_tmp = sorted(str(p.relative_to(t.parent)) for t in tmpdirs if t.is_dir() for p in t.iterdir())
    return {"run_dir": sorted(in_run), "ril_staging": staging, "tmpdir": in_tmp,
            "lock_holder": common.run_dir_holder(run_dir)}


# ----------------------------------------------------------------------------------------------- trials


def make_plans(trials: int, seed: int, iterations: int, ref_seconds: dict[int, float]) -> list[dict]:
    """`trials` seeded kill plans: one of each event kind (two of "right after the last iteration" and of the
    final checkpoint before summary.json), the rest uniform random times over the uninterrupted run's wall time;
    each with a random --checkpoint-every of 1 or 2."""
    rng = random.Random(seed)
    fixed = [{"event": "iteration", "k": iterations}, {"event": "iteration", "k": iterations},
             {"event": "final_checkpoint"}, {"event": "final_checksums"}, {"event": "final_checkpoint"},
             {"event": "iteration", "k": rng.randint(1, iterations - 1)},
             {"event": "iteration", "k": rng.randint(1, iterations - 1)},
             {"event": "checkpoint_tmp", "n": rng.randint(1, iterations // 2)},
             {"event": "checkpoint_tmp", "n": rng.randint(1, iterations // 2)},
             {"event": "learning_curve"}, {"event": "tmp_file"}, {"event": "summary"},
             {"event": "ril_training"}, {"event": "render", "video": True}]
    plans = []
    for i in range(trials):
        p = dict(fixed[i]) if i < len(fixed) else {"event": "time"}
        p["checkpoint_every"] = rng.choice((1, 2))
        p.setdefault("video", False)
        plans.append(p)
    if trials > len(fixed):  # the last fixed slot: a kill of the run and then of its resume
        plans[-1]["event"] = "double"
    for p in plans:
        t = ref_seconds[p["checkpoint_every"]]
        if p["event"] in ("time", "double"):
            p["at"] = round(rng.uniform(0.0, t), 2)
        if p["event"] == "double":
            p["resume_at"] = round(rng.uniform(0.0, t), 2)
    rng.shuffle(plans)
    return plans


def reference(work: Path, iterations: int, checkpoint_every: int, log: Path) -> dict:
    """An uninterrupted run and what the trials are compared with."""
    run_dir = work / f"reference_ce{checkpoint_every}"
    shutil.rmtree(run_dir, ignore_errors=True)
    tmp = work / "tmp" / run_dir.name
    flags = run_flags(work, iterations, checkpoint_every, video=False)
    result = run_to_end(flags, run_dir, child_env(work, tmp), log, resume=False)
    if result["rc"] != 0:
        raise RuntimeError(f"the reference run failed: {result['tail']}")
    cache = work / "cache"
    rows, torn = metrics_rows(run_dir / "metrics.jsonl")
    step, arrays = policy_arrays(run_dir)
    return {"dir": str(run_dir), "seconds": result["seconds"], "rows": rows, "torn": torn,
            "summary": comparable_summary(run_dir / "summary.json", run_dir, cache),
            "config": comparable_config(run_dir / "config.json", run_dir, cache),
            "steps": sorted(n for n in _ckpt_names(run_dir) if n.isdigit()), "policy_step": step, "policy": arrays,
            "leftovers": leftovers(run_dir, cache, [tmp]), "group": result["group"]}


def run_trial(i: int, plan: dict, work: Path, iterations: int, ref: dict, log: Path) -> dict:
    """One trial: the killed run (and, for "double", its killed resume), then runs to completion; the checks."""
    run_dir = work / f"trial{i:02d}"
    shutil.rmtree(run_dir, ignore_errors=True)
    cache = work / f"cache_cold{i:02d}" if plan["event"] == "ril_training" else work / "cache"
    if plan["event"] == "ril_training":
        shutil.rmtree(cache, ignore_errors=True)
    flags = run_flags(work, iterations, plan["checkpoint_every"], plan["video"], cache)
    tmpdirs: list[Path] = []

    def env_for(name: str) -> dict:
        tmpdirs.append(work / "tmp" / f"{run_dir.name}_{name}")
        return child_env(work, tmpdirs[-1])

    t0 = time.time()
    kills = [killed_run(flags, run_dir, env_for("killed"), log, Trigger(plan, run_dir, cache, iterations), False)]
    then = plan.get("then") or ({"event": "time", "at": plan["resume_at"]} if plan["event"] == "double" else None)
    if then is not None:  # the run that continues it is killed too
        has_ckpt = any(n.isdigit() for n in _ckpt_names(run_dir))
        again = Trigger(then, run_dir, cache, iterations)
        kills.append(killed_run(flags, run_dir, env_for("killed_resume"), log, again, has_ckpt))
    has_ckpt = any(n.isdigit() for n in _ckpt_names(run_dir))
    done = run_to_end(flags, run_dir, env_for("complete"), log, resume=True)
    how = "resume"
    if done["rc"] == 2 and any("nothing to resume" in line for line in done["tail"]):
        how = "restart (no checkpoint: --resume refused in one line)"
        done = run_to_end(flags, run_dir, env_for("restart"), log, resume=False)
    # (An empty-cache trial trains its RIL initialisation into its own cache: the same policy, under another path.)
    checks = compare_with(ref, run_dir, cache, plan["video"]) if done["rc"] == 0 else {
        "completion": f"exit status {done['rc']}: {done['tail'][-2:]}"}
    left = leftovers(run_dir, cache, tmpdirs)
    survivors = [s for k in kills for s in k["group"]["survivors"]] + done["group"]["survivors"]
    problems = {k: v for k, v in checks.items() if v}
    for name in ("run_dir", "ril_staging", "tmpdir"):
        if left[name]:
            problems[f"left in {name}"] = left[name]
    if left["lock_holder"]:
        problems["lock"] = left["lock_holder"]
    if survivors:
        problems["survivors"] = [s["cmd"][:80] for s in survivors]
    return {"trial": i, "plan": plan, "kills": kills, "killed": all(k["killed"] for k in kills), "had_checkpoint": has_ckpt, "completion": how,
            "completion_rc": done["rc"], "completion_seconds": done["seconds"], "checks": checks, "leftovers": left,
            "problems": problems, "ok": not problems, "seconds": round(time.time() - t0, 1)}


def describe_plan(p: dict) -> str:
    if p.get("then"):
        return f"{describe_plan({**p, 'then': None})}, then {describe_plan(p['then'])}"
    e = p["event"]
    if e == "time":
        return f"t={p['at']:.1f}s"
    if e == "double":
        return f"t={p['at']:.1f}s, resume t={p['resume_at']:.1f}s"
    if e == "iteration":
        return f"after row {p['k']}"
    if e == "checkpoint_tmp":
        return f"ckpt tmp #{p['n']}"
    return e + (" (video)" if p.get("video") else "")


def table(results: list[dict]) -> str:
    lines = ["| # | kill moment | ce | killed at | last row / checkpoints at kill | completion | metrics | summary | "
             "policy | leftovers / survivors | ok |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        k = r["kills"][0]
        st = k["state"]
        ckpts = ",".join(str(int(n)) if n.isdigit() else "tmp" for n in st["checkpoints"]) or "-"
        at = " + ".join(f"{x['at_s']:.1f}s" if x["killed"] else f"not killed (ended {x['at_s']:.1f}s)"
                        for x in r["kills"])
        c = r["checks"]
        extra = {k2: v for k2, v in r["problems"].items() if k2 not in ("metrics", "summary", "policy")}
        lines.append(f"| {r['trial']} | {describe_plan(r['plan'])} | {r['plan']['checkpoint_every']} | {at} | "
                     f"{st['last_row']} / {ckpts}{' / summary' if st['summary'] else ''} | "
                     f"{r['completion'].split(' ')[0]} | {'=' if not c.get('metrics') else 'DIFF'} | "
                     f"{'=' if not c.get('summary') else 'DIFF'} | {'=' if not c.get('policy') else 'DIFF'} | "
                     f"{'; '.join(f'{a}: {b}' for a, b in extra.items()) or 'none'} | "
                     f"{'yes' if r['ok'] else 'NO'} |")
    return "\n".join(lines)


def snapshot(work: Path, commit: str = "HEAD") -> tuple[Path, str]:
    """experiments/ and rpl_jax/ of `commit` (git archive: the repository is only read) in `work`/code; (folder,
    short commit)."""
    code = work / "code"
    shutil.rmtree(code, ignore_errors=True)
    code.mkdir(parents=True)
    sha = subprocess.run(["git", "rev-parse", "--short", commit], cwd=REPO, capture_output=True, text=True,
                         check=True).stdout.strip()
    archive = subprocess.run(["git", "archive", "--format=tar", sha, "experiments", "rpl_jax"], cwd=REPO,
                             capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(code)], input=archive, check=True)
    return code, sha


def prepare(work: Path) -> None:
    """The synthetic play-data file of every run (tests/synthetic.py's, 4 demos of 80 steps)."""
    sys.path.insert(0, str(REPO / "tests"))
    from synthetic import synthetic_play_data

    work.mkdir(parents=True, exist_ok=True)
    if not (work / "play.npz").exists():
        synthetic_play_data(work / "play.npz")


def run(trials: int, seed: int, iterations: int, work: Path, plans: list[dict] | None = None,
        log=print, code: str = "worktree") -> dict:
    """Reference runs (one per --checkpoint-every used), then the trials; the report. `code`: "worktree" (run the
    checkout as it is) or a commit to run a snapshot of (`snapshot`)."""
    prepare(work)
    if code == "worktree":
        CODE["dir"], ran = REPO, _commit()
    else:
        CODE["dir"], ran = snapshot(work, code)
        ran = f"{ran} (a snapshot of the commit, git archive)"
    run_log = work / "runs.log"
    t_start = time.time()
    refs: dict[int, dict] = {}
    needed = sorted({p["checkpoint_every"] for p in plans}) if plans else [1, 2]
    for ce in needed:
        refs[ce] = reference(work, iterations, ce, run_log)
        log(f"reference run, checkpoints every {ce}: {refs[ce]['seconds']:.1f} s")
    plans = plans or make_plans(trials, seed, iterations, {ce: r["seconds"] for ce, r in refs.items()})
    results = []
    for i, plan in enumerate(plans):
        plan.setdefault("video", False)
        r = run_trial(i, plan, work, iterations, refs[plan["checkpoint_every"]], run_log)
        results.append(r)
        k = r["kills"][0]
        log(f"trial {i:2d} {describe_plan(plan):28s} ce {plan['checkpoint_every']}: killed at {k['at_s']:6.2f} s "
            f"(rows {k['state']['last_row']}, checkpoints {k['state']['checkpoints']}), {r['completion'][:7]} -> "
            f"{'ok' if r['ok'] else 'PROBLEMS ' + json.dumps(r['problems'])[:400]} ({r['seconds']:.0f} s)")
    ok = sum(r["ok"] for r in results)
    not_killed = [r["trial"] for r in results if not r["killed"]]
    report = {
        "what": "kill -9 of python -m experiments.rpl at seeded moments, each followed by --resume to completion, "
                "compared with an uninterrupted run",
        "command": " ".join(["python", "-m", "benchmarks.kill_trials", *sys.argv[1:]]),
        "commit": ran, "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "machine": {"host": platform.node(), "cpus": os.cpu_count(), "platform": platform.platform(),
                    "python": platform.python_version()},
        "settings": {"trials": len(results), "seed": seed, "iterations": iterations,
                     "flags": run_flags(Path("<work>"), iterations, 1, False)},
        "references": {str(ce): {"seconds": r["seconds"], "rows": len(r["rows"]), "checkpoints": r["steps"],
                                 "leftovers": r["leftovers"], "survivors": r["group"]["survivors"]}
                       for ce, r in refs.items()},
        "outcome": {"trials": len(results), "ok": ok, "failed": len(results) - ok,
                    "killed_before_first_checkpoint": sum(not r["had_checkpoint"] for r in results),
                    "ended_before_their_kill_moment": not_killed,
                    "problems": {r["trial"]: r["problems"] for r in results if not r["ok"]}},
        "seconds": round(time.time() - t_start, 1),
        "trials": results,
    }
    report["table"] = table(results)
    return report


def _commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True,
                             timeout=10, check=False)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO,
                               capture_output=True, text=True, timeout=10, check=False).stdout.strip()
        return out.stdout.strip() + (" (with uncommitted changes)" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--trials", type=int, default=24, help="kill trials (>= 20 for the full set of moments)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the kill moments")
    parser.add_argument("--iterations", type=int, default=8, help="iterations of every run")
    parser.add_argument("--work", default="", help="working folder (default: a new temporary folder, removed)")
    parser.add_argument("--keep", action="store_true", help="keep the working folder")
    parser.add_argument("--out", default="", help="write the report JSON here")
    parser.add_argument("--code", default="HEAD", help="the commit whose snapshot runs (default HEAD), or "
                        "'worktree': the checkout as it is, uncommitted edits included")
    args = parser.parse_args(argv)
    work = Path(args.work).absolute() if args.work else Path(tempfile.mkdtemp(prefix="kill_trials_"))
    try:
        report = run(args.trials, args.seed, args.iterations, work, code=args.code)
    finally:
        if not args.work and not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    print(report["table"])
    print(f"{report['outcome']['ok']} of {report['outcome']['trials']} trials ok ({report['seconds']:.0f} s)")
    if args.out:
        from experiments import common

        common.write_json(args.out, {k: v for k, v in report.items() if k != "table"} | {"table": report["table"]})
        print(f"wrote {args.out}")
    return report


if __name__ == "__main__":
    main()
