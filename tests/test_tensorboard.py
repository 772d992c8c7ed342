"""--tensorboard: TensorBoard event files beside metrics.jsonl whose scalars, read back with TensorBoard's own
EventAccumulator, equal metrics.jsonl's rows (float32, TensorBoard's scalar type), for a tiny experiments.rpl run
that is stopped and resumed (the rows past the checkpoint are redone) and for experiments.rpl_all's per-goal lists
and experiments.imitation's steps; off by default.

Cost: one tiny experiments.rpl run in C MuJoCo (the tiny_rpl_work flags of the driver tests, 40-step episodes) of 4
iterations, stopped after 3 and resumed in the same process, and one of 2 without the flag; 4 RIL steps of
experiments.imitation's train_imitation; experiments.rpl_all on tests/test_rpl_all.py's toy kitchen up to its first
chunk (~20 s, its compile); MetricsLog alone with both drivers' row shapes.
"""

from __future__ import annotations

import numpy as np
import pytest
from synthetic import tiny_rpl_work

from experiments import common, logging_tb, rpl

event_accumulator = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")


def tensorboard_scalars(directory) -> dict[str, list[tuple[int, float]]]:
    """tag -> [(step, value)] of the event files in `directory`, as TensorBoard reads them (restart purges
    applied)."""
    acc = event_accumulator.EventAccumulator(str(directory), size_guidance={event_accumulator.SCALARS: 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def jsonl_scalars(path, step_key: str) -> dict[str, list[tuple[int, float]]]:
    """The same mapping from metrics.jsonl (lists as tag/i), values rounded to float32."""
    out: dict[str, list] = {}
    for row in common.read_metrics(path):
        for tag, value in logging_tb.scalar_items(row, step_key):
            out.setdefault(tag, []).append((int(row[step_key]), float(np.float32(value))))
    return out


def assert_events_equal_jsonl(directory, step_key: str) -> dict:
    events, rows = tensorboard_scalars(directory), jsonl_scalars(directory / "metrics.jsonl", step_key)
    assert rows and events.keys() == rows.keys()
    for tag in rows:
        assert sorted(events[tag]) == sorted(rows[tag]), tag
    return events


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    return tiny_rpl_work(tmp_path_factory.mktemp("tensorboard"), 40, "--physics=c", "--no-video")


def test_rpl_run_stopped_and_resumed_writes_the_rows_of_metrics_jsonl(work):
    # Stopped after iteration 3 with its newest checkpoint at 2: the resume truncates metrics.jsonl to iteration 2
    # and redoes 3 (as after a kill), so the first invocation's iteration 3 must be gone from the events too.
    run_dir = work["root"] / "run"
    args = work["base"] + [f"--run-dir={run_dir}", "--tensorboard", "--iterations=4", "--checkpoint-every=2"]
    assert rpl.cli(args + ["--stop-after=3"]) == {"stopped_at": 3}
    first = assert_events_equal_jsonl(run_dir, "iteration")
    assert [s for s, _ in first["rrf/success"]] == [1, 2, 3]
    rpl.cli(args + ["--resume"])
    events = assert_events_equal_jsonl(run_dir, "iteration")
    assert [s for s, _ in events["rrf/success"]] == [1, 2, 3, 4]  # one iteration 3: the redone one
    assert [s for s, _ in events["eval/mean_success"]] == [4]  # the final evaluation, merged into row 4
    assert len(list(run_dir.glob(logging_tb.EVENTS_GLOB))) == 1


def test_off_by_default(work):
    run_dir = work["root"] / "plain"
    rpl.cli(work["base"] + [f"--run-dir={run_dir}"])
    assert (run_dir / "metrics.jsonl").exists() and not list(run_dir.glob(logging_tb.EVENTS_GLOB))


def test_other_drivers_have_the_flag():
    from experiments import imitation, rpl_all

    for cls in (imitation.ImitationConfig, rpl_all.RPLAllConfig, rpl.RPLConfig):
        assert cls().tensorboard is False
    assert "tensorboard" in rpl._VOLATILE and "tensorboard" in rpl_all._VOLATILE  # a resume may switch it


def test_metrics_log_rows_of_rpl_all_and_imitation(tmp_path):
    # experiments.rpl_all's rows: one number per goal (tags key/0, key/1); a resume truncates metrics.jsonl to its
    # checkpoint and reopens the log.
    path = tmp_path / "all" / "metrics.jsonl"
    with logging_tb.MetricsLog(path, "iteration", tensorboard=True) as log:
        for it in range(1, 5):
            log.append({"iteration": it, "rrf/success": [0.1 * it, 0.5], "npg/kl": [it * 1e-3, 2e-3],
                        "note": "not a number"})
    common.truncate_metrics(path, 2, key="iteration")
    with logging_tb.MetricsLog(path, "iteration", tensorboard=True) as log:
        log.append({"iteration": 3, "rrf/success": [0.9, 0.8], "npg/kl": [0.0, 1.0]})
    events = assert_events_equal_jsonl(path.parent, "iteration")
    assert sorted(events) == ["npg/kl/0", "npg/kl/1", "rrf/success/0", "rrf/success/1"]
    assert events["rrf/success/0"] == [(1, pytest.approx(0.1)), (2, pytest.approx(0.2)), (3, pytest.approx(0.9))]

    # experiments.imitation: train_imitation's rows keyed by "step".
    path = tmp_path / "ril" / "metrics.jsonl"
    with logging_tb.MetricsLog(path, "step", tensorboard=True) as log:
        for step in (10, 20):
            log.append({"step": step, "time": 0.5 * step, "low/nll": -float(step), "flag": True})
    events = assert_events_equal_jsonl(path.parent, "step")
    assert events["low/nll"] == [(10, -10.0), (20, -20.0)] and events["flag"] == [(10, 1.0), (20, 1.0)]

    # Off: metrics.jsonl only.
    path = tmp_path / "off" / "metrics.jsonl"
    with logging_tb.MetricsLog(path, "step") as log:
        log.append({"step": 1, "x": 1.0})
    assert common.read_metrics(path) == [{"step": 1, "x": 1.0}] and not list(path.parent.glob("events*"))


def test_imitation_writes_events_with_the_flag(tmp_path):
    import jax
    from synthetic import synthetic_play_data

    from experiments import datasets, training
    from rpl_jax.networks import PolicyConfig
    from rpl_jax.ril import RILConfig

    data = datasets.DataConfig(dataset=str(synthetic_play_data(tmp_path / "play.npz")), w_low=10, w_high=30)
    relay, *_ = datasets.load_relay_data(data, log=lambda *a: None)
    training.train_imitation(RILConfig(), PolicyConfig(), relay, jax.random.PRNGKey(0), steps=4, chunk_steps=2,
                              run_dir=tmp_path / "ril", progress=False, tensorboard=True)
    assert [s for s, _ in assert_events_equal_jsonl(tmp_path / "ril", "step")["time"]] == [2, 4]


def test_rpl_all_writes_events_with_the_flag(tmp_path):
    # On tests/test_rpl_all.py's toy kitchen, stopped after its first chunk (no distillation, no evaluation): the
    # rows of the fine-tuning loop, one number per goal.
    import dataclasses

    from test_rollout import ToyKitchen
    from test_rpl_all import _config

    from experiments import rpl_all

    config = dataclasses.replace(_config(tmp_path), tensorboard=True, stop_after=2)
    assert rpl_all.main(config, env=ToyKitchen()) == {"stopped_at": 2}
    events = assert_events_equal_jsonl(tmp_path / "run", "iteration")
    assert [s for s, _ in events["rrf/success/1"]] == [1, 2]  # the second goal's
