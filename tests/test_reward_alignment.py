"""benchmarks.reward_alignment: the windows, the hovering behaviour and the two reward timings, on hand-made demos."""

import numpy as np

from benchmarks import reward_alignment as RA


def _demos():
    """Two 41-step demos: in 0 only the arm moves (joint 0, 0.055 rad a step), in 1 the arm and the slide cabinet."""
    states = np.zeros((2, 41, 30), np.float32)
    ramp = np.linspace(0.0, 2.2, 41, dtype=np.float32)
    states[:, :, 0] = ramp
    states[1, :, 19] = ramp  # the slide cabinet's joint (an element)
    return states, np.array([41, 41])


def test_windows_and_hover_paths():
    states, lengths = _demos()
    starts, paths = RA.windows(states, lengths, w=30, stride=5)
    assert starts.shape == (6, 30) and paths.shape == (6, 30, 30)  # t = 0, 5, 10 in each demo
    np.testing.assert_array_equal(paths[0, -1], states[0, 30])
    hover = RA.hover_paths(starts, paths[:, -1], w=30, reach=10)
    np.testing.assert_allclose(hover[:, 9:, :RA.ARM], np.broadcast_to(paths[:, -1:, :RA.ARM], (6, 21, RA.ARM)))
    np.testing.assert_array_equal(hover[:, :, RA.ARM:], np.broadcast_to(starts[:, None, RA.ARM:], (6, 30, 21)))


def test_per_step_sparse_reward_pays_hovering_more_than_the_demo_where_nothing_moves():
    states, lengths = _demos()
    starts, paths = RA.windows(states, lengths, w=30, stride=5)
    subgoals = paths[:, -1]
    hover = RA.hover_paths(starts, subgoals, w=30, reach=10)
    d_sum, d_last = RA.window_returns("sparse", 0.3, paths, subgoals)
    h_sum, h_last = RA.window_returns("sparse", 0.3, hover, subgoals)
    arm_only = slice(0, 3)  # demo 0's windows
    # The demo is within 0.3 of its subgoal for its last 6 steps (5 x 0.055 < 0.3); hovering, 1.65 rad away at the
    # start and closing 0.165 a step, from step 9 on: 22 steps.
    np.testing.assert_array_equal(d_sum[arm_only], 6.0)
    np.testing.assert_array_equal(h_sum[arm_only], 22.0)
    # Paid at the window's end, both reach the subgoal there; where the cabinet moves, only the demo does.
    np.testing.assert_array_equal(d_last, 1.0)
    np.testing.assert_array_equal(h_last, [1, 1, 1, 0, 0, 0])


def test_arm_pull_and_pull_pairs():
    states, lengths = _demos()
    actions = np.zeros((2, 41, 9), np.float32)
    actions[:, :, 0] = 0.5  # toward the subgoal along joint 0
    actions[:, :, 1] = 3.0  # sideways: no pull
    st, gs, acts, cls = RA.pull_pairs(states, actions, lengths, w=30, stride=5, still=0.02, eps=0.3)
    assert st.shape == (18, 30) and gs.shape == (18, 30) and acts.shape == (18, 9)  # 6 windows x 3 offsets
    np.testing.assert_array_equal(cls, [0] * 9 + [2] * 9)  # demo 0: arm only; demo 1: the cabinet moves 1.65
    np.testing.assert_allclose(RA.arm_pull(st, gs, acts), 0.5, rtol=1e-6)
