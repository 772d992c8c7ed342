"""Goal-batched RRF: vmap over K goals equals K separate runs, padding is harmless, and the goal axis sharded
over 2 forced CPU devices (subprocess) equals the single-device run."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest

from rpl_jax import train
from rpl_jax.kitchen_rules import stack_goals
from rpl_jax.networks import PolicyConfig, init_hierarchical
from rpl_jax.pg import NPGConfig
from rpl_jax.rrf import RRFConfig, make_rrf

sys.path.insert(0, str(Path(__file__).parent))
from test_rollout import GOAL_A, GOAL_B, ToyKitchen, toy_goal  # noqa: E402

GOALS = [GOAL_A, GOAL_B, toy_goal([0, 0, 0.5, 0, 0, 0, 0.5, 0, 0], ("hinge cabinet",))]
CONFIG = RRFConfig(num_rollouts=4, num_steps=12, high_period=4, low_reward="euclidean",
                   npg=NPGConfig(delta=0.05))


def _close(a, b, old, tol=1e-2):
    """Two trees agree: equal where nothing was trained, and the updates (a - old, b - old) agree to a relative
    L2 `tol` over the whole tree. Vmapped and separate runs differ in float reduction order, which the
    conjugate-gradient solve amplifies to ~0.5 % of the NPG step; a wrong key or goal would differ by ~100 %."""
    flat = [np.concatenate([np.ravel(np.asarray(x, np.float64)) for x in jax.tree.leaves(t)]) for t in (a, b, old)]
    da, db = flat[0] - flat[2], flat[1] - flat[2]
    assert np.linalg.norm(da - db) <= tol * np.linalg.norm(db) + 1e-7, (np.linalg.norm(da - db), np.linalg.norm(db))


def _setup():
    env = ToyKitchen()
    init, train_iteration, _ = make_rrf(env, CONFIG)
    params = init_hierarchical(jax.random.PRNGKey(0), PolicyConfig(hidden=(16, 16)))
    states = train.init_goals(init, jax.random.PRNGKey(1), params, stack_goals(GOALS))
    return init, train_iteration, params, states


@pytest.fixture(scope="module")
def setup():
    return _setup()


def test_init_goals_shapes_and_keys(setup):
    init, _, params, states = setup
    assert train.num_goals(states) == 3
    np.testing.assert_array_equal(states.goal.state[1], GOAL_B.state)
    # goal 1's state is what init gives with fold_in(key, 1) on its own
    alone = init(jax.random.fold_in(jax.random.PRNGKey(1), 1), params, None, GOAL_B)
    for a, b in zip(jax.tree.leaves(train.index_tree(states, 1)), jax.tree.leaves(alone)):
        np.testing.assert_array_equal(a, b)


def test_batched_equals_separate_and_padding(setup):
    _, train_iteration, _, states = setup
    key = jax.random.PRNGKey(7)
    batched = jax.jit(train.make_goal_batched(train_iteration))
    new, metrics = batched(states, key)
    assert metrics["rrf/success"].shape == (3,)
    single = jax.jit(train_iteration)
    for k in range(3):
        want, want_m = single(train.index_tree(states, k), jax.random.fold_in(key, k))
        _close(train.index_tree(new, k), want, train.index_tree(states, k))
        np.testing.assert_allclose(metrics["npg/kl"][k], want_m["npg/kl"], rtol=1e-2)
    # padded to 4 goals: the 3 real goals are unchanged, the pad is flagged
    padded, valid = train.pad_goals(states, 2)
    np.testing.assert_array_equal(valid, [True, True, True, False])
    new_p, _ = batched(padded, key)
    _close(train.index_tree(new_p, 2), train.index_tree(new, 2), train.index_tree(states, 2))


def test_single_device_mesh_is_plain_vmap(setup):
    _, train_iteration, _, states = setup
    mesh = train.goal_mesh(jax.devices()[:1])
    sharded, valid = train.shard_goals(states, mesh)
    assert valid.all()
    a, ma = jax.jit(train.make_goal_batched(train_iteration, mesh))(sharded, jax.random.PRNGKey(3))
    b, mb = jax.jit(train.make_goal_batched(train_iteration))(states, jax.random.PRNGKey(3))
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)


def _chunk_traces(train_iteration, states, mesh, pinned: bool) -> int:
    """How many programs the driver's chunk (rpl_all's way: `place_driver_state`, `make_chunk` of the goal-batched
    iteration, the state donated) builds over three chunks, with its outputs pinned to the inputs' placement or
    left to XLA."""
    states = jax.tree.map(lambda x: x.copy(), states)  # the chunk donates its input: the caller's stays whole
    state, shardings = train.place_driver_state(train.DriverState(rrf=states, key=jax.random.PRNGKey(5)), mesh)
    kw = {"out_shardings": (shardings, None)} if pinned else {}
    chunk = jax.jit(train.make_chunk(train.make_goal_batched(train_iteration, mesh if mesh.size > 1 else None), 1),
                    donate_argnums=0, **kw)
    for _ in range(3):
        state, _ = chunk(state)
    assert jax.tree.map(lambda x: x.sharding, state) == shardings or not pinned
    return chunk._cache_size()


def test_the_drivers_chunk_compiles_once(setup):
    """Left to XLA, the state comes back placed otherwise (the key on the mesh, weights replicated) and the second
    chunk traces and compiles everything again; pinned to its input's placement, it does once."""
    _, train_iteration, _, states = setup
    mesh = train.goal_mesh(jax.devices()[:1])
    assert _chunk_traces(train_iteration, states, mesh, pinned=False) == 2
    assert _chunk_traces(train_iteration, states, mesh, pinned=True) == 1


_SHARDED_SCRIPT = textwrap.dedent("""
    import json, sys
    import jax, numpy as np
    sys.path.insert(0, {tests!r})
    from test_multigoal import _setup
    from rpl_jax import train
    assert jax.device_count() == 2, jax.devices()
    _, train_iteration, _, states = _setup()
    mesh = train.goal_mesh()
    sharded, valid = train.shard_goals(states, mesh)
    assert len(sharded.iteration.sharding.device_set) == 2
    fn = jax.jit(train.make_goal_batched(train_iteration, mesh))
    key = jax.random.PRNGKey(11)
    for i in range(2):
        sharded, metrics = fn(sharded, jax.random.fold_in(key, i))
    out = train.index_tree(jax.device_get(sharded), slice(0, 3))
    np.savez({out!r}, *[np.asarray(x) for x in jax.tree.leaves(out)])
    from test_multigoal import _chunk_traces
    traces = _chunk_traces(train_iteration, states, mesh, pinned=True)
    print(json.dumps({{"valid": valid.tolist(), "success": np.asarray(metrics["rrf/success"]).tolist(),
                      "traces": traces}}))
""")


def test_sharded_over_two_cpu_devices_equals_single_device(setup, tmp_path):
    _, train_iteration, _, states = setup
    out = tmp_path / "sharded.npz"
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               XLA_FLAGS="--xla_force_host_platform_device_count=2 --xla_cpu_use_fusion_emitters=false")
    script = _SHARDED_SCRIPT.format(tests=str(Path(__file__).parent), out=str(out))
    proc = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report["valid"] == [True, True, True, False] and report["traces"] == 1
    fn = jax.jit(train.make_goal_batched(train_iteration))
    key = jax.random.PRNGKey(11)
    start = states
    for i in range(2):
        states, metrics = fn(states, jax.random.fold_in(key, i))
    got = np.load(out)
    assert len(got.files) == len(jax.tree.leaves(states))
    got_tree = jax.tree.unflatten(jax.tree.structure(states), [got[f"arr_{i}"] for i in range(len(got.files))])
    _close(got_tree, states, start)
    np.testing.assert_allclose(report["success"][:3], np.asarray(metrics["rrf/success"]), atol=1e-6)
