"""rpl_jax.train: the chunk under lax.scan and the drivers' host loop (`run_chunks`), on a counter state."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rpl_jax.train import DriverState, make_chunk, run_chunks


def _iteration(state, key):
    """A toy train_iteration: the state counts iterations and sums one uniform draw per iteration."""
    return {"n": state["n"] + 1, "s": state["s"] + jax.random.uniform(key)}, {"n": state["n"] + 1}


def _start():
    return DriverState(rrf={"n": jnp.int32(0), "s": jnp.float32(0)}, key=jax.random.PRNGKey(3))


def test_chunks_of_any_size_give_the_same_state():
    # Two chunks of 2 iterations and one of 4 draw the same keys: the key is carried in the DriverState.
    two, four = jax.jit(make_chunk(_iteration, 2)), jax.jit(make_chunk(_iteration, 4))
    a, ma = two(_start())
    a, mb = two(a)
    b, m4 = four(_start())
    assert int(a.rrf["n"]) == 4 and float(a.rrf["s"]) == float(b.rrf["s"]) > 0
    np.testing.assert_array_equal(np.concatenate([ma["n"], mb["n"]]), m4["n"])
    assert m4["n"].shape == (4,)


def _record(calls):
    def on_chunk(it, state, metrics, seconds, checkpoint):
        assert seconds >= 0 and int(state.rrf["n"]) == it and metrics["n"].shape == (2,)
        calls.append((it, checkpoint))
    return on_chunk


@pytest.mark.parametrize("stop_after,on_stop,expected,stopped", [
    (0, False, [(2, False), (4, True), (6, False), (8, True), (10, True)], False),  # 10: the last iteration
    (4, False, [(2, False), (4, True)], True),
    (6, False, [(2, False), (4, True), (6, False)], True),  # stopped between checkpoints: none written
    (6, True, [(2, False), (4, True), (6, True)], True),
    (10, False, [(2, False), (4, True), (6, False), (8, True), (10, True)], False),  # reaches the end: no stop
])
def test_run_chunks_checkpoints_and_stops(stop_after, on_stop, expected, stopped):
    chunk, calls = jax.jit(make_chunk(_iteration, 2)), []
    state, it, was_stopped = run_chunks(chunk, _start(), 0, 10, 2, _record(calls), checkpoint_every=4,
                                        stop_after=stop_after, checkpoint_on_stop=on_stop)
    assert calls == expected and was_stopped is stopped and it == expected[-1][0] == int(state.rrf["n"])


def test_run_chunks_resumes_where_it_started():
    # A resume at iteration 6 runs 6 -> 10 and counts --stop-after from there; at the end it runs nothing.
    chunk, calls = jax.jit(make_chunk(_iteration, 2)), []
    first, _, _ = run_chunks(chunk, _start(), 0, 6, 2, lambda *a: None)
    _, it, stopped = run_chunks(chunk, first, 6, 10, 2, _record(calls), checkpoint_every=4, stop_after=2)
    assert calls == [(8, True)] and it == 8 and stopped
    calls.clear()
    state, it, stopped = run_chunks(chunk, first, 6, 6, 2, _record(calls))
    assert calls == [] and it == 6 and not stopped and state is first


class _Clock:
    """A fake time.time() that the chunk and the host work advance: chunks of `chunk_s` seconds (the first also
    `compile_s`), `host_s` seconds of on_chunk work after each."""

    def __init__(self, chunk_s=10.0, compile_s=30.0, host_s=2.0):
        self.now, self.chunk_s, self.compile_s, self.host_s, self.chunks = 0.0, chunk_s, compile_s, host_s, 0

    def __call__(self):
        return self.now

    def chunk(self, inner):
        def run(state):
            self.now += self.chunk_s + (self.compile_s if self.chunks == 0 else 0.0)
            self.chunks += 1
            return inner(state)
        return run

    def on_chunk(self, record):
        def on_chunk(*args):
            record(*args)
            self.now += self.host_s
        return on_chunk


@pytest.mark.parametrize("deadline,expected,stopped", [
    # chunk ends at 40 (compile), 52, 64, 76, 88, 100: after the one at 100 another would end at 112 > 100
    (100.0, [(2, False), (4, True), (6, False), (8, True), (10, False), (12, True)], True),
    # the first chunk's compile counts in its prediction: 40 + 40 > 75, so it stops after one, checkpointed
    (75.0, [(2, True)], True),
    # a deadline past the run's end changes nothing; one the last chunk would pass is not a stop either
    (1e9, [(2 * i, i % 2 == 0 or i == 10) for i in range(1, 11)], False),
    (148.0, [(2 * i, i % 2 == 0 or i == 10) for i in range(1, 11)], False),
])
def test_run_chunks_stops_at_the_last_chunk_that_fits_the_deadline(deadline, expected, stopped):
    clock, calls = _Clock(), []
    chunk = clock.chunk(jax.jit(make_chunk(_iteration, 2)))
    state, it, was_stopped = run_chunks(chunk, _start(), 0, 20, 2, clock.on_chunk(_record(calls)),
                                        checkpoint_every=4, deadline=deadline, clock=clock)
    assert calls == expected and was_stopped is stopped and it == expected[-1][0] == int(state.rrf["n"])
    if stopped:  # it ended before the deadline, not past it
        assert clock.now <= deadline + clock.host_s


def test_run_chunks_times_the_chunk_not_its_dispatch():
    """A jitted chunk returns as soon as it is dispatched (JAX runs it asynchronously, on a CPU too); the seconds
    that on_chunk gets, and that --stop-after-seconds predicts from, must include its computation."""
    import time

    class Pending:  # a result whose computation ends 0.2 s after it is handed back
        def block_until_ready(self):
            time.sleep(0.2)
            return self

    def chunk(state):
        return state, {"n": Pending()}

    seen = []
    run_chunks(chunk, _start(), 0, 2, 1, lambda it, s, m, seconds, c: seen.append(seconds))
    assert len(seen) == 2 and min(seen) >= 0.2, seen
