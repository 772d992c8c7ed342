"""experiments.compare on the toy env: a 3-method smoke run (imitation -> fine-tuning / replay -> curves, table, PNG),
every method's runner built and traced (no compile), one-line errors before any compile, and the smoke run in
pieces (--stop-after, --resume) giving its numbers exactly."""

import dataclasses
import json
import re
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from synthetic import write_random_walk_play
from test_rollout import ToyKitchen

from experiments import compare, compare_methods, compare_report
from rpl_jax import baselines as BL
from rpl_jax import kitchen_rules as KR
from rpl_jax import train
from rpl_jax.networks import init_hierarchical, init_policy
from rpl_jax.rrf import RRFConfig

ROOT = Path(__file__).resolve().parents[1]
GOALS = ("microwave,kettle", "light,slider")


def _dataset(path: Path) -> Path:
    """8 synthetic 30-step demos (random walks near the initial pose) in the play-data format."""
    return write_random_walk_play(path, num=8, horizon=30, step=0.03)


def _config(tmp: Path, **kw) -> compare.CompareConfig:
    fields = {
        "methods": ("rpl_npg", "pretrain_low", "nearest"), "goals": GOALS, "num_goals": 0, "seeds": (0, 1),
        "iterations": 2, "eval_every": 1, "eval_rollouts": 2, "imitation_steps": 20, "imitation_chunk_steps": 10,
        "hiro_period": 4, "tag": "smoke", "out_dir": str(tmp / "results"), "progress": False,
        "data": compare.DataConfig(dataset=str(_dataset(tmp / "play.npz")), cache_dir=str(tmp / "cache"), w_low=10,
                                   w_high=30),
        "rrf": RRFConfig(num_rollouts=2, num_steps=12, high_period=4, demo_batch_size=8, iril_capacity=2),
    }
    fields.update(kw)
    return dataclasses.replace(compare.PRESETS["tiny"], **fields)


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("compare")
    mp = pytest.MonkeyPatch()
    mp.setattr(compare.common, "git_commit", lambda: "abc1234")  # no git in tests
    calls = []
    train = compare_methods.train_imitation  # what Context.imitation calls
    mp.setattr(compare_methods, "train_imitation",
               lambda cfg, *a, **k: calls.append(cfg.method) or train(cfg, *a, **k))
    try:
        report = compare.main(_config(tmp), env=ToyKitchen())
    finally:
        mp.undo()
    return tmp, report, calls


def test_smoke_run_writes_curves_table_and_png(smoke):
    tmp, report, _ = smoke
    out = tmp / "results"
    md, png, js = (out / f"compare_smoke.{ext}" for ext in ("md", "png", "json"))
    assert report["paths"] == {"md": str(md), "png": str(png), "json": str(js)}
    text = md.read_text()
    for name in ("rpl_npg", "pretrain_low", "nearest"):
        assert f"(`{name}`)" in text
    assert "commit abc1234" in text and "command: `" in text and "2 goals x 2 seeds" in text
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    saved = json.loads(js.read_text())
    assert saved["info"]["commit"] == "abc1234" and saved["info"]["command"]
    for name, r in saved["methods"].items():
        assert r["points"] == [0, 1, 2]
        for k in ("success", "success_ever", "step_completion"):
            arr = np.asarray(r[k])
            assert arr.shape == (4, 3), (name, k, arr.shape)  # [goals x seeds, evaluation points]
            assert np.all((arr >= 0) & (arr <= (1 if "success" in k else 4)))
            np.testing.assert_allclose(r[f"{k}_mean"], arr.mean(0))
            np.testing.assert_allclose(r[f"{k}_std"], arr.std(0))
        assert np.asarray(r["train_success"]).shape == ((4, 2) if name != "nearest" else (4, 0))
        # FrankaKitchen-v1's task count: every goal element reached at some step, so never below the success at the
        # episode's end (the toy env reports its elements as the kitchen does).
        tasks = np.asarray(r["success_tasks"])
        assert tasks.shape == (4, 3) and np.all((tasks >= 0) & (tasks <= 1))
        assert np.all(tasks >= np.asarray(r["success"]) - 1e-6), name
        np.testing.assert_allclose(r["success_tasks_mean"], tasks.mean(0))
    assert "| final success, tasks counted as FrankaKitchen-v1 |" in text
    assert saved["methods"]["rpl_npg"]["info"][0] == {"high_period": 4}
    assert len(saved["methods"]["nearest"]["info"][0]["demos"]) == 2


def test_smoke_run_shares_the_imitation_between_methods(smoke):
    # rpl_npg and pretrain_low start from the same RIL policy: one RIL per seed, none for nearest neighbour.
    _, report, calls = smoke
    assert calls == ["ril", "ril"]
    assert set(report["results"]) == {"rpl_npg", "pretrain_low", "nearest"}


def test_a_run_killed_part_way_keeps_the_methods_it_finished(tmp_path, monkeypatch):
    # The report is rewritten after every method; one cut short says how many of the methods it holds.
    monkeypatch.setattr(compare.common, "git_commit", lambda: "abc1234")
    run_method = compare.run_method

    def killed_at_the_second(name, *a, **k):
        if name == "rpl_npg":
            raise KeyboardInterrupt  # what a timeout's signal or Ctrl-C does mid-method
        return run_method(name, *a, **k)

    monkeypatch.setattr(compare, "run_method", killed_at_the_second)

    def interrupted_exit(err, message):  # in place of printing the line and os._exit(130): the test goes on
        raise SystemExit(message)

    monkeypatch.setattr(compare.common, "interrupted_exit", interrupted_exit)
    with pytest.raises(SystemExit) as stopped:
        compare.main(_config(tmp_path, methods=("nearest", "rpl_npg"), seeds=(0,)), env=ToyKitchen())
    assert str(stopped.value).startswith("interrupted in method rpl_npg; 1 of 2 methods finished (nearest)")
    assert str(stopped.value).endswith("; continue with --resume (method rpl_npg from its start)")
    assert not (tmp_path / "results" / ".compare_smoke.lock").exists()
    text = (tmp_path / "results" / "compare_smoke.md").read_text()
    assert text.startswith("# RPL vs baselines: 1 of 2 methods, 2 goals, 1 seed\n")
    assert "(`nearest`)" in text and "(`rpl_npg`)" not in text
    saved = json.loads((tmp_path / "results" / "compare_smoke.json").read_text())
    assert set(saved["methods"]) == {"nearest"}


def test_unbatched_seeds_run_alone_and_batched_seeds_keep_their_own_initialisation(tmp_path):
    # --no-batch-seeds: seed 1 of a (0, 1) run is the run of seed 1 alone (its own stream, bit for bit on CPU).
    kw = {"methods": ("rpl_npg",), "iterations": 1, "tag": ""}
    pair = compare.main(_config(tmp_path, seeds=(0, 1), batch_seeds=False, **kw), env=ToyKitchen())["results"]
    alone = compare.main(_config(tmp_path, seeds=(1,), batch_seeds=False, **kw), env=ToyKitchen())["results"]
    for k in ("success", "step_completion", "train_success"):
        np.testing.assert_array_equal(pair["rpl_npg"][k][2:], alone["rpl_npg"][k])
    # Batched (the default): one program of seeds x goals members, each seed's members from its own RIL policy.
    built = []
    build = compare.build_runner
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(compare, "build_runner", lambda name, ctx, seed: built.append(build(name, ctx, seed)) or built[-1])
        both = compare.main(_config(tmp_path, seeds=(0, 1), **kw), env=ToyKitchen())
    assert both["info"]["batch_seeds"] and len(built) == 2
    assert np.asarray(both["results"]["rpl_npg"]["success"]).shape == (4, 2)
    w0, w1 = (jax.tree.leaves(r.states.params.low)[0] for r in built)
    assert w0.shape[0] == 2 and not np.allclose(w0, w1)  # [K] goals per seed, different initialisations


def _fake_imitation(ctx):
    """Context.imitation without training (the runners only need the policies' shapes)."""
    c = ctx.config

    def imitation(method, seed, w_low=None):
        key = jax.random.PRNGKey(seed)
        if method == "oracle":
            return init_hierarchical(key, c.policy), BL.make_oracle_data(ctx.relay(w_low), c.oracle_threshold)
        if method == "ril":
            return init_hierarchical(key, c.policy)
        return init_policy(key, c.policy)

    return imitation


def test_every_method_builds_and_its_iteration_traces(tmp_path):
    config = _config(tmp_path, methods=tuple(compare.METHODS), data=compare.DataConfig(
        dataset=str(_dataset(tmp_path / "play.npz")), cache_dir=str(tmp_path / "cache"), w_low=10, w_high=130))
    compare.validate(config)
    from experiments.datasets import load_relay_data

    relay, play, _, _ = load_relay_data(config.data, log=lambda *_: None)
    env = ToyKitchen()
    goals = KR.stack_goals([KR.make_goal(g) for g in GOALS])
    ctx = compare.Context(config, env, goals, relay, play, log=lambda *_: None)
    ctx.imitation = _fake_imitation(ctx)
    # rpl_npg and pretrain_low run in the smoke test; the ablations differ from rpl_npg in settings only.
    traced = {"rpl_dapg", "rpl_iril", "bc_npg", "dapg_gcbc", "oracle", "hiro"}
    for name in compare.METHODS:
        runner = compare.build_runner(name, ctx, seed=0)
        policy = runner.policy(runner.states)
        one = jax.tree.map(lambda x: x[0], policy)
        goal = jax.tree.map(lambda x: np.broadcast_to(x[0], (2,) + x.shape[1:]), goals)
        ro = jax.eval_shape(runner.rollout, one, jax.random.PRNGKey(0), goal)
        assert ro.states.shape == (13, 2, 30), name
        if name in traced:
            states, metrics = jax.eval_shape(train.make_goal_batched(runner.iteration), runner.states,
                                             jax.random.PRNGKey(0))
            assert metrics[runner.train_success].shape == (2,), name
            assert jax.tree.structure(states) == jax.tree.structure(runner.states), name
    assert compare.build_runner("oracle", ctx, 0).info["high_period"] >= 1
    assert compare.build_runner("rpl_w60", ctx, 0).info["high_period"] == 60
    assert compare.build_runner("hiro", ctx, 0).info["high_period"] == 4
    # The *_high_mean methods are their RPL variant with the high level's mean in the training rollouts.
    assert compare.build_runner("rpl_iril_high_mean", ctx, 0).high_mean
    assert not compare.build_runner("rpl_iril", ctx, 0).high_mean
    # --flat-log-std starts the flat baselines at that exploration noise (None: the imitation's).
    ctx.config = dataclasses.replace(config, flat_log_std=-2.5)
    for name in ("bc_npg", "dapg_gcbc"):
        np.testing.assert_array_equal(compare.build_runner(name, ctx, 0).states.params.net["log_std"], -2.5)


@pytest.mark.parametrize("change, needle", [
    ({"methods": ("rpl_npg", "ppo")}, "unknown method(s) ppo; valid methods: rpl_npg, rpl_dapg"),
    ({"methods": ()}, "no methods given"),
    ({"methods": ("hiro", "hiro")}, "methods repeat"),
    ({"iterations": 3, "eval_every": 2}, "must be a multiple of --eval-every"),
    ({"methods": ("rpl_w60",)}, "W_l up to 60 needs --data.w-high >= it"),
    ({"flat_reward": "dense"}, "--flat-reward must be one of sparse"),
    ({"seeds": ()}, "--seeds must be distinct"),
    ({"goals": ("microwave,lamp",)}, "unknown kitchen element 'lamp'"),
    ({"physics": "gpu"}, "--physics must be one of mjx, c"),
    ({"stop_after": 3, "eval_every": 2, "iterations": 4},
     "--stop-after (3) must be 0 or a positive multiple of --eval-every (2)"),
    ({"checkpoint_every": -2}, "--checkpoint-every (-2) must be 0 or a positive multiple of --eval-every (1)"),
    ({"merge": ("a.json",), "resume": True}, "--merge runs no method: drop --resume and --stop-after"),
])
def test_validate_errors(tmp_path, change, needle):
    with pytest.raises(ValueError, match=None) as err:
        compare.validate(_config(tmp_path, **change))
    assert needle in str(err.value), str(err.value)


@pytest.mark.parametrize("args, needle", [
    (["--methods", "rpl_npg", "ppo"], "valid methods: rpl_npg, rpl_dapg, rpl_iril, bc_npg"),
    (["--preset", "huge"], "valid presets: tiny, paper, ablations"),
    (["--resume", "--tag", "t"], "compare_t.json does not exist and "),
])
def test_cli_errors_are_one_line_exit_2(args, needle, tmp_path):
    proc = subprocess.run([sys.executable, "-m", "experiments.compare", *args, "--out-dir", str(tmp_path / "r")],
                          cwd=ROOT, capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 2, proc.stderr[-2000:]
    err = [ln for ln in proc.stderr.strip().splitlines() if "warp" not in ln.lower()]
    assert len(err) == 1 and err[0].startswith("error:") and needle in err[0], proc.stderr
    assert not (tmp_path / "r").exists()


def parts_data(path: Path) -> dict:
    return json.loads(path.read_text())


def test_merge_combines_runs_of_one_comparison_and_refuses_others(smoke, tmp_path, capsys):
    tmp, report, _ = smoke
    saved = json.loads(Path(report["paths"]["json"]).read_text())
    # Split the smoke run into two files as two processes would have written them, then merge them back.
    parts = []
    for i, names in enumerate((("rpl_npg",), ("pretrain_low", "nearest"))):
        part = {**saved, "info": {**saved["info"], "commit": f"c{i}"},
                "methods": {k: saved["methods"][k] for k in names}}
        parts.append(tmp_path / f"part{i}.json")
        parts[-1].write_text(json.dumps(part))
    # Given in the other order, the methods still come in the registry's order.
    out = compare.main(dataclasses.replace(compare.PRESETS["tiny"], merge=tuple(map(str, parts[::-1])), tag="merged",
                                           out_dir=str(tmp_path / "m")))
    merged = json.loads((tmp_path / "m" / "compare_merged.json").read_text())
    assert list(merged["methods"]) == ["rpl_npg", "pretrain_low", "nearest"]
    for name, r in merged["methods"].items():
        np.testing.assert_array_equal(r["success"], saved["methods"][name]["success"])
    assert merged["info"]["commit"] == "c1, c0" and len(merged["sources"]) == 2
    # A merged file's sources are lists already: merged again beside a run of one of them, each is named once.
    assert compare._union(["H200, H100", "H100"]) == "H200, H100" and compare._union(["c1, c0", "c2"]) == "c1, c0, c2"
    # The merged file keeps the runs' settings (not the merging command's) and names every method merged.
    assert merged["config"]["goals"] == list(GOALS) and merged["config"]["seeds"] == [0, 1]
    assert merged["config"]["methods"] == ["rpl_npg", "pretrain_low", "nearest"]
    text = (tmp_path / "m" / "compare_merged.md").read_text()
    assert "(`pretrain_low`)" in text and "merged from `" in text and "2 goals x 2 seeds" in text
    assert out["paths"]["png"].endswith("compare_merged.png")

    # A run with other seeds is another comparison, as is one in C MuJoCo (a file from before --physics was MJX);
    # a method in two files is ambiguous; a missing file is named.
    other = {**saved, "info": {**saved["info"], "seeds": [5]}}
    (tmp_path / "other.json").write_text(json.dumps(other))
    old = {**parts_data(parts[1]), "info": {k: v for k, v in saved["info"].items() if k != "physics"}}
    (tmp_path / "old.json").write_text(json.dumps(old))
    compare.main(dataclasses.replace(compare.PRESETS["tiny"], merge=(str(parts[0]), str(tmp_path / "old.json")),
                                     out_dir=str(tmp_path / "o")))
    in_c = {**saved, "info": {**saved["info"], "physics": "c"}}
    (tmp_path / "c.json").write_text(json.dumps(in_c))
    for files, needle in (((parts[0], tmp_path / "other.json"), "differs from"),
                          ((tmp_path / "old.json", tmp_path / "c.json"), "in physics ('c' vs 'mjx')"),
                          ((parts[0], parts[0]), "method rpl_npg is in more than one file"),
                          ((parts[0], tmp_path / "missing.json"), "no such file")):
        with pytest.raises((ValueError, FileNotFoundError), match=re.escape(needle)):
            compare.main(dataclasses.replace(compare.PRESETS["tiny"], merge=tuple(map(str, files)),
                                             out_dir=str(tmp_path / "x")))
    # Runs of other settings are other comparisons, however equal their budget: reset noise, or fine-tuning flags
    # that methods of both files read; nearest neighbour fine-tunes nothing and merges beside RPL of any flags.
    def variant(name, methods, **changes):
        config = {**saved["config"], **{k: {**saved["config"][k], **v} for k, v in changes.items()}}
        (tmp_path / name).write_text(json.dumps({**saved, "config": config,
                                                 "methods": {k: saved["methods"][v] for k, v in methods.items()}}))
        return str(tmp_path / name)

    noisy = variant("noisy.json", {"nearest": "nearest"}, env={"reset_noise": 0.1})
    rpl_lstd = variant("lstd.json", {"rpl_dapg": "rpl_npg"}, rrf={"finetune_log_std": -3.0})
    near_lstd = variant("near_lstd.json", {"nearest": "nearest"}, rrf={"finetune_log_std": -3.0})
    for files, needle in (((parts[0], noisy), "in setting env.reset_noise (0.1 vs 0.0)"),
                          ((parts[0], near_lstd, rpl_lstd), "in setting rrf.finetune_log_std (-3.0 vs None)")):
        with pytest.raises(ValueError, match=re.escape(needle)):
            compare.read_merge(tuple(map(str, files)))
    assert list(compare.read_merge((str(parts[0]), near_lstd))[0]) == ["rpl_npg", "nearest"]
    # A run of rpl_npg with --high-rollout mean is the method rpl_npg_high_mean: it merges beside rpl_npg (the
    # run_a / run_c_high_mean pair of results/compare_cpu_fixed).
    mean = {**parts_data(parts[0]), "config": {**saved["config"], "rrf": {**saved["config"]["rrf"],
                                                                            "high_rollout": "mean"}}}
    (tmp_path / "mean.json").write_text(json.dumps(mean))
    results, _, _, config = compare.read_merge((str(parts[0]), str(tmp_path / "mean.json"), str(parts[1])))
    assert list(results) == ["rpl_npg", "pretrain_low", "nearest", "rpl_npg_high_mean"]
    assert config["rrf"]["high_rollout"] == "sample"

    # On the command line a refusal is one line and exit code 2 (validate reads the files before main runs).
    capsys.readouterr()
    with pytest.raises(SystemExit) as err:
        compare.cli(["--merge", str(parts[0]), str(tmp_path / "other.json"), "--out-dir", str(tmp_path / "x")])
    assert err.value.code == 2
    line = capsys.readouterr().err.strip()
    assert line.startswith("error: --merge: ") and "differs from" in line and "\n" not in line
    assert not (tmp_path / "x").exists()


def test_every_kind_of_method_in_c_mujoco(tmp_path, monkeypatch):
    """--physics c: the fine-tuning rollouts (relay, flat DAPG, HIRO) and every evaluation stepped by C MuJoCo in
    the kitchen's MjModel (two (seed, goal) members, one after the other), reported as such; nearest
    neighbour's C evaluation is `evaluation.evaluate_act_c` of the replayed demo with the member's key."""
    from experiments.evaluation import evaluate_act_c
    from rpl_jax import c_rollout
    from rpl_jax.env_mjx import KitchenConfig, KitchenEnv

    monkeypatch.setattr(compare.common, "git_commit", lambda: "abc1234")
    config = _config(tmp_path, methods=("rpl_npg", "dapg_gcbc", "hiro", "nearest"), goals=GOALS[:1], iterations=1,
                     physics="c", env=KitchenConfig(episode_length=12), tag="c")
    env = KitchenEnv(config.env)
    report = compare.main(config, env=env)
    saved = json.loads(Path(report["paths"]["json"]).read_text())
    assert saved["info"]["physics"] == "c"
    assert "physics C MuJoCo on the host" in Path(report["paths"]["md"]).read_text()
    for name in ("rpl_npg", "dapg_gcbc", "hiro"):
        r = saved["methods"][name]
        assert np.asarray(r["success"]).shape == (2, 2) and np.asarray(r["train_success"]).shape == (2, 1)
        assert np.all(np.asarray(r["step_completion"]) >= 0) and np.all(np.asarray(r["step_completion"]) <= 2)
    # Nearest neighbour at iteration 0, member 1 (seed 1): the same numbers by hand.
    relay, play, _, _ = compare.load_relay_data(config.data)
    goals = compare.make_goals([KR.parse_goal(GOALS[0])], play, config.data.goal_state)
    actions, _ = BL.nearest_neighbour_actions(relay, train.index_tree(goals, 0))
    key = jax.random.split(jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(0), 0x5EED), 0), 2)[1]
    ev = evaluate_act_c(env, c_rollout.replay_act, np.asarray(actions), key, goals, config.eval_rollouts)
    assert saved["methods"]["nearest"]["step_completion"][1][0] == pytest.approx(float(ev["eval/step_completion"][0]))
    # The task count comes from the C scorer's element flags, as in MJX.
    assert saved["methods"]["nearest"]["success_tasks"][1][0] == pytest.approx(float(ev["eval/success_tasks"][0]))
    for name in ("rpl_npg", "dapg_gcbc", "hiro", "nearest"):
        r = saved["methods"][name]
        assert np.all(np.asarray(r["success_tasks"]) >= np.asarray(r["success"])), name

    # The final policies of the methods experiments.evaluate runs as compare does, one plain checkpoint per (seed,
    # goal); HIRO (its own action rule) and nearest neighbour (no policy) have none. experiments.evaluate reads one
    # alone (goal, play data, env and H from its meta).
    from experiments import checkpoint_eval
    root = compare.policies_root(config)
    assert sorted(p.name for p in root.iterdir()) == ["dapg_gcbc", "rpl_npg"]
    slug = KR.goal_slug(KR.parse_goal(GOALS[0]))
    for name, kind in (("rpl_npg", "hierarchical"), ("dapg_gcbc", "flat")):
        assert sorted(p.name for p in (root / name).iterdir()) == ["seed0", "seed1"]
        params, meta = compare.common.load_policy(root / name / "seed1" / slug)
        assert (compare.common.policy_kind(params), meta["goal"], meta["method"], meta["seed"], meta["iteration"],
                meta["physics"]) == (kind, list(KR.parse_goal(GOALS[0])), name, 1, 1, "c")
        assert list(meta["goal_states"]) == [",".join(KR.parse_goal(GOALS[0]))]  # evaluated without play data
    result = checkpoint_eval.main(checkpoint_eval.EvaluateConfig(
        checkpoint=str(root / "rpl_npg" / "seed0" / slug), physics="c", eval_rollouts=2, seeds=1, num_steps=12))
    assert result["goal"] == list(KR.parse_goal(GOALS[0])) and result["high_period"] == 4


def test_table_reports_each_members_change_from_its_own_iteration_0():
    # Two members: one starts high and loses 10 points, the other starts at 0 and gains 30: +10 +- 20 points, while
    # the means alone (5 -> 15 %) would hide that one member fell.
    curves = {"success": np.array([[0.2, 0.15, 0.1], [0.0, 0.1, 0.3]]),
              "success_ever": np.array([[0.2, 0.15, 0.1], [0.0, 0.1, 0.3]]),
              "step_completion": np.array([[1.0, 1.2, 1.5], [0.5, 0.5, 0.4]]),
              "train_success": np.zeros((2, 2))}
    r = compare.aggregate([{"points": [0, 1, 2], "curves": curves, "seconds": 3.0, "info": {}}])
    info = {"title": "t", "seeds": [0], "num_goals": 2, "eval_rollouts": 4, "iterations": 2, "num_rollouts": 2,
            "num_steps": 12, "imitation_steps": 20, "goals": ["a", "b"], "data_version": "v", "num_demos": 8,
            "device": "cpu", "commit": "abc1234", "command": "c"}
    text = compare_report.format_table({"rpl_npg": r}, info)
    header, _, row = text.splitlines()[2:5]
    cells = dict(zip([c.strip() for c in header.split("|")[1:-1]], [c.strip() for c in row.split("|")[1:-1]]))
    assert cells["success at iteration 0"] == "10.0 +- 10.0 %" and cells["final success"] == "20.0 +- 10.0 %"
    assert cells["change in success"] == "+10.0 +- 20.0 pts"
    assert cells["change in step completion"] == "+0.20 +- 0.30"  # +0.5 and -0.1
    assert cells["best success"] == "20.0 % (it. 2)" and cells["seconds"] == "3"
    assert cells["final success, tasks counted as FrankaKitchen-v1"] == "-"  # not recorded: a dash, not a zero
    with_tasks = compare.aggregate([{"points": [0, 1, 2], "curves": {**curves, "success_tasks": np.array(
        [[0.2, 0.3, 0.4], [0.0, 0.1, 0.6]])}, "seconds": 3.0, "info": {}}])
    row = compare_report.format_table({"rpl_npg": with_tasks}, info).splitlines()[4]
    assert dict(zip(cells, [c.strip() for c in row.split("|")[1:-1]]))[
        "final success, tasks counted as FrankaKitchen-v1"] == "50.0 +- 10.0 %"
    # A seed without the count (a method checkpointed before compare recorded it) leaves the column out whole.
    mixed = compare.aggregate([{"points": [0, 1, 2], "curves": curves, "seconds": 1.0, "info": {}},
                               {"points": [0, 1, 2], "curves": {**curves, "success_tasks": curves["success"]},
                                "seconds": 1.0, "info": {}}])
    assert "success_tasks" not in mixed
    flat = dict(r, success=np.array([[0.1, 0.1, 0.1], [0.2, 0.2, 0.2 - 1e-9]]))
    assert "| +0.0 +- 0.0 pts |" in compare_report.format_table({"rpl_npg": flat}, info)  # not "-0.0"


def test_curve_colours_stay_distinct_past_ten_methods():
    """Fig. 5's 11 methods (and the 12-row CPU table) get distinct colours, no dark/light tab20 pair side by side."""
    from matplotlib import colormaps

    for n in (3, 10, 11, 12, 20):
        colours = compare_report.curve_colours(n)
        assert len(colours) == n and len(set(colours)) == n
    tab20 = colormaps["tab20"].colors
    pairs = {frozenset((tab20[i], tab20[i + 1])) for i in range(0, 20, 2)}
    twelve = compare_report.curve_colours(12)
    assert not any(frozenset(ab) in pairs for ab in zip(twelve, twelve[1:]))
    assert len(compare_report.curve_colours(25)) == 25  # every method of METHODS at once still plots



def _report_curves(path: Path) -> dict:
    """A report's numbers per method: every curve, mean and std (not the seconds, which differ run to run)."""
    return {name: {k: v for k, v in r.items() if k != "seconds"}
            for name, r in json.loads(path.read_text())["methods"].items()}


def test_stop_after_and_resume_give_the_uninterrupted_runs_numbers(smoke, tmp_path, monkeypatch, capsys):
    # The smoke run in pieces of one iteration: stopped in rpl_npg, before pretrain_low, in pretrain_low, then run
    # to the end. The report is the uninterrupted run's number for number (CPU), and no checkpoint is left.
    monkeypatch.setattr(compare.common, "git_commit", lambda: "abc1234")
    pieces = _config(tmp_path, tag="pieces", stop_after=1)
    out, ckpts = tmp_path / "results", tmp_path / "results" / "compare_pieces.checkpoints"

    def run(**change) -> tuple[dict, str]:
        capsys.readouterr()
        report = compare.main(dataclasses.replace(pieces, **change), env=ToyKitchen())
        return report, capsys.readouterr().out.strip().splitlines()[-1]

    def refused(needle: str, **change) -> None:
        with pytest.raises(ValueError) as err:
            compare.validate(dataclasses.replace(pieces, **change))
        assert needle in str(err.value) and "\n" not in str(err.value), str(err.value)

    report, line = run()
    assert report["stopped_at"] == {"method": "rpl_npg", "iteration": 1}
    assert line.startswith("stopped in method rpl_npg after iteration 1 of 2 (--stop-after 1); none of the 3 "
                           "methods finished; continue with --resume: ") and line.endswith(" --resume"), line
    assert not (out / "compare_pieces.json").exists() and (ckpts / "rpl_npg").is_dir()
    # What is saved is never overwritten by a fresh run, and a resume of other settings or of nothing is refused,
    # each in one line; the volatile flags may change.
    refused(f"{ckpts} holds the checkpoints of a stopped run (methods rpl_npg); pass --resume")
    refused(f"--resume: {ckpts / 'rpl_npg'} was written with other settings (fingerprint ", resume=True,
            eval_rollouts=3)
    refused(f"--resume: {out / 'compare_other.json'} does not exist and {out / 'compare_other.checkpoints'} holds "
            "no checkpoint, so there is nothing to resume", resume=True, tag="other")
    compare.validate(dataclasses.replace(pieces, resume=True, stop_after=0, progress=True, checkpoint_every=2,
                                         physics_threads=1))

    report, line = run(resume=True)  # rpl_npg's last iteration: then pretrain_low would be past the budget
    assert report["stopped_at"] == {"method": "pretrain_low", "iteration": 0}
    assert line.startswith("stopped before method pretrain_low (--stop-after 1); 1 of 3 methods finished (rpl_npg), "
                           f"in {out / 'compare_pieces.json'}; continue with --resume: "), line
    assert list(json.loads((out / "compare_pieces.json").read_text())["methods"]) == ["rpl_npg"]
    assert not ckpts.exists()
    refused(f"{out / 'compare_pieces.json'} holds 1 of the 3 methods of a stopped run of these settings; pass "
            "--resume", stop_after=0)
    refused("--resume: " + str(out / "compare_pieces.json") + " was written with other settings", resume=True,
            iterations=4)

    report, line = run(resume=True)
    assert report["stopped_at"] == {"method": "pretrain_low", "iteration": 1} and (ckpts / "pretrain_low").is_dir()
    report, _ = run(resume=True, stop_after=0)
    assert _report_curves(out / "compare_pieces.json") == _report_curves(Path(smoke[1]["paths"]["json"]))
    assert not ckpts.exists()



def test_a_time_limited_piece_stops_checkpointed_and_resumes_to_the_same_numbers(smoke, tmp_path, monkeypatch,
                                                                                 capsys):
    # --stop-after-seconds (paper_pipeline.sh's pieces) with a limit the first chunk already uses up: the run stops
    # after it, in rpl_npg, checkpointed, and says why; the resume gives the uninterrupted run's report.
    monkeypatch.setattr(compare.common, "git_commit", lambda: "abc1234")
    piece = _config(tmp_path, tag="timed", stop_after_seconds=1e-3)
    capsys.readouterr()
    report = compare.main(piece, env=ToyKitchen())
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert report["stopped_at"] == {"method": "rpl_npg", "iteration": 1}
    assert line.startswith("stopped in method rpl_npg after iteration 1 of 2 (--stop-after-seconds 0.001: one more "
                           "chunk would end past it); none of the 3 methods finished; continue with --resume"), line
    assert (tmp_path / "results" / "compare_timed.checkpoints" / "rpl_npg").is_dir()
    compare.main(dataclasses.replace(piece, resume=True, stop_after_seconds=1e6), env=ToyKitchen())
    assert (_report_curves(tmp_path / "results" / "compare_timed.json")
            == _report_curves(Path(smoke[1]["paths"]["json"])))


def test_chunks_smaller_than_the_evaluation_spacing_give_the_same_run(tmp_path, monkeypatch, capsys):
    # Evaluations every 2 iterations, one jitted chunk each (the default) against chunks of one iteration
    # (paper_pipeline.sh's cut), the latter stopped by --stop-after-seconds after iteration 1, between two
    # evaluations, and resumed: the same curves, number for number (CPU).
    monkeypatch.setattr(compare.common, "git_commit", lambda: "abc1234")
    base = _config(tmp_path, methods=("rpl_npg",), seeds=(0,), eval_every=2, iterations=4)
    out = tmp_path / "results"
    compare.main(dataclasses.replace(base, tag="whole"), env=ToyKitchen())
    cut = dataclasses.replace(base, tag="cut", iters_per_chunk=1)
    capsys.readouterr()
    report = compare.main(dataclasses.replace(cut, stop_after_seconds=1e-3), env=ToyKitchen())
    assert report["stopped_at"] == {"method": "rpl_npg", "iteration": 1}, capsys.readouterr().out
    compare.main(dataclasses.replace(cut, resume=True), env=ToyKitchen())
    assert _report_curves(out / "compare_cut.json") == _report_curves(out / "compare_whole.json")
    with pytest.raises(ValueError, match=r"--iters-per-chunk \(3\) must be 0 or a divisor of --eval-every \(2\)"):
        compare.validate(dataclasses.replace(base, iters_per_chunk=3))


def test_interrupted_lines_say_where_a_resume_goes_on(tmp_path):
    config = _config(tmp_path, methods=("nearest", "rpl_npg", "hiro"), iterations=4)
    report = tmp_path / "results" / "compare_smoke.json"
    at_3 = compare.Position("rpl_npg", (0, 1), 3, ((0, 1), 2))
    assert compare.interrupted_message(config, ["nearest"], at_3) == (
        f"interrupted in method rpl_npg after iteration 3 of 4; 1 of 3 methods finished (nearest), in {report}; "
        "continue with --resume (method rpl_npg from its checkpoint of iteration 2)")
    # Seeds one after another: which seed; a checkpoint but no method finished is enough to resume.
    alone = dataclasses.replace(config, batch_seeds=False)
    seed_1 = compare.Position("rpl_npg", (1,), 1, ((0,), 4))
    assert compare.interrupted_message(alone, [], seed_1) == (
        "interrupted in method rpl_npg (seed 1) after iteration 1 of 4; none of the 3 methods finished; continue "
        "with --resume (method rpl_npg from its checkpoint of iteration 4 (seed 0))")
    assert compare.interrupted_message(config, [], compare.Position("rpl_npg", (0, 1), 2, ((0, 1), 2))) == (
        "interrupted in method rpl_npg after iteration 2 of 4; none of the 3 methods finished; continue with --resume")
    assert compare.interrupted_message(config, [], compare.Position("nearest")) == (
        "interrupted in method nearest, before any of the 3 methods finished or was checkpointed; start it again "
        "without --resume")


@pytest.mark.parametrize("method", ["rpl_iril", "rpl_dapg", "dapg_gcbc", "hiro", "oracle"])
def test_a_checkpoint_restores_every_kind_of_training_state_whole(tmp_path, method):
    # What a checkpoint leaves out (IRIL's demos and sampling tables, DAPG's demos) comes back from init's state:
    # the restored state is the saved one, leaf for leaf. A seed group's end is a checkpoint of its own.
    config = _config(tmp_path, methods=(method,), batch_seeds=False)
    relay, play, _, _ = compare.load_relay_data(config.data, log=lambda *_: None)
    goals = KR.stack_goals([KR.make_goal(g) for g in GOALS])
    ctx = compare.Context(config, ToyKitchen(), goals, relay, play, log=lambda *_: None)
    ctx.imitation = _fake_imitation(ctx)
    runner = compare.build_runner(method, ctx, seed=0)
    # A state of later iterations: other policies and, in IRIL's ring, rollouts after the demos (the demos stay).
    rrf = runner.states.replace(params=jax.tree.map(lambda x: x + 1, runner.states.params))
    if method == "rpl_iril":
        d = rrf.relay_data
        rrf = rrf.replace(relay_data=d.replace(states=d.states.at[..., d.num_demos:, :, :].add(1.0)))
    state = compare.DriverState(rrf=rrf, key=jax.random.PRNGKey(5))
    fresh = compare.DriverState(rrf=runner.states, key=jax.random.PRNGKey(0))
    position = compare.Position(method)
    saved = compare.MethodCheckpoints(config, method, "fp", position)
    evals = [{"success": np.array([0.5, 0.0])}]
    saved.save(0, (0,), 1, runner.policy(state.rrf), state.replace(rrf=runner.store(state.rrf)), evals, [], 2.0)
    saved.close()
    again = compare.MethodCheckpoints(dataclasses.replace(config, resume=True), method, "fp", position)
    assert again.resumes(0) and again.first_group() == 0 and position.checkpoint == ((0,), 1)
    it, got, got_evals, _, seconds = again.restore(fresh, runner.store, runner.restore)
    assert (it, seconds) == (1, 2.0) and np.array_equal(got_evals[0]["success"], evals[0]["success"])
    if method in ("rpl_iril", "rpl_dapg", "dapg_gcbc"):  # the demos are not in the checkpoint
        assert runner.states.relay_data is not None
        assert not any("'relay_data', 'cum_low'" in k for k in again._open().stored_paths())
    assert jax.tree.structure(got) == jax.tree.structure(state)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(state)):
        np.testing.assert_array_equal(a, b)
    # Seed 0's end: seed 1 starts afresh, seed 0's curves are kept.
    result = {"points": [0, 1], "curves": {"success": np.zeros((2, 2))}, "seconds": 1.0, "info": {}}
    again.finish_group(0, (0,), runner.policy(state.rrf), [result])
    again.close()
    last = compare.MethodCheckpoints(dataclasses.replace(config, resume=True), method, "fp", position)
    assert last.first_group() == 1 and not last.resumes(1) and len(last.done) == 1
    np.testing.assert_array_equal(last.done[0]["curves"]["success"], np.zeros((2, 2)))


def test_final_policies_are_the_trained_ones(tmp_path, monkeypatch):
    """Seeds one after another (--no-batch-seeds): seed 0's saved final policies are bitwise the policies of the
    checkpoint written at its end (kept here), and seed 1's differ from them."""
    import orbax.checkpoint as ocp
    monkeypatch.setattr(compare.common, "git_commit", lambda: "abc1234")
    monkeypatch.setattr(compare.MethodCheckpoints, "remove", lambda self: self.close())  # keep them to compare
    config = _config(tmp_path, methods=("rpl_npg", "dapg_gcbc", "nearest"), batch_seeds=False, tag="final")
    compare.main(config, env=ToyKitchen())
    root, k = compare.policies_root(config), len(GOALS)
    for name in ("rpl_npg", "dapg_gcbc"):
        step = compare.checkpoint_root(config) / name / f"{config.iterations:012d}"  # group 0 (seed 0) done
        assert compare.common.checkpoint_meta(step)[1]["seeds"] == [0]
        slugs = [KR.goal_slug(KR.parse_goal(g)) for g in GOALS]
        seed0 = [compare.common.load_policy(root / name / "seed0" / s)[0] for s in slugs]
        seed1 = [compare.common.load_policy(root / name / "seed1" / s)[0] for s in slugs]
        template = jax.tree.map(ocp.utils.to_shape_dtype_struct, train.stack_trees(seed0))
        at_end = ocp.StandardCheckpointer().restore(step / "policy", template)  # [K] members of seed 0
        for j in range(k):
            for a, b in zip(jax.tree.leaves(seed0[j]), jax.tree.leaves(train.index_tree(at_end, j)), strict=True):
                np.testing.assert_array_equal(a, b)
            assert any(not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(seed0[j]),
                                                               jax.tree.leaves(seed1[j]), strict=True))
    assert not (root / "nearest").exists()
