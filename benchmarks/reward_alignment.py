"""Does the low level's subgoal reward prefer imitating the demos to hovering? A CPU analysis on play data.

    python -m benchmarks.reward_alignment --data .data/play_closed384.npz [--policy RUN/checkpoints:LABEL ...]

For every window of W steps in the play demos (start t, subgoal g = s_{t+W}, as the relay high level
commands a state ~W steps ahead), the per-step low-level reward (`rrf.low_reward`, summed over the window as RRF
sums it) is computed for two behaviours:
  demo:  the demo's own states s_{t+1..t+W} (what relay imitation taught the low level to do);
  hover: the arm moves to g's arm pose in `--reach` steps (straight line in joint space) and holds it, while every
         scene element stays where it was at t (no manipulation at all).
If hover earns more than demo, fine-tuning on that reward pays the low level to stop manipulating: the decline of
task success under a rising low-level reward seen on the GPU (BENCHMARKS.md). The same numbers for a reward paid
only at the window's last step show whether that variant would rank the two the other way.

With `--policy` checkpoints (`experiments.common.load_policy`), it also reports how hard each low level's mean
action drives the arm toward the subgoal's arm pose (the action's component along s_arm -> g_arm, states 0, 10
and 20 steps into each window), beside the demos' own actions: a low level that learns to hover pushes harder.
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from rpl_jax.kitchen_rules import BONUS_THRESH
from rpl_jax.rrf import LOW_REWARDS, low_reward

ARM = 9  # qpos[0:9]: 7 arm joints and 2 fingers; the rest are the scene elements
STILL = 0.02  # element change in a window below which nothing is being manipulated


def window_starts(lengths: np.ndarray, w: int, stride: int) -> list[tuple[int, int]]:
    """(demo, t) of every window of w steps (t every `stride` steps) that fits inside its demo."""
    return [(i, t) for i, n in enumerate(lengths) for t in range(0, int(n) - w, stride)]


def windows(states: np.ndarray, lengths: np.ndarray, w: int, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """(starts s_t [N, S], demo states s_{t+1..t+w} [N, w, S]) of every window inside a demo."""
    idx = window_starts(lengths, w, stride)
    return (np.asarray([states[i, t] for i, t in idx]),
            np.asarray([states[i, t + 1: t + w + 1] for i, t in idx]))


def hover_paths(starts: np.ndarray, subgoals: np.ndarray, w: int, reach: int) -> np.ndarray:
    """[N, w, S]: the arm goes straight to the subgoal's arm pose in `reach` steps and stays; elements stay put."""
    frac = np.minimum(np.arange(1, w + 1) / reach, 1.0)[None, :, None]  # [1, w, 1]
    arm = starts[:, None, :ARM] + frac * (subgoals[:, None, :ARM] - starts[:, None, :ARM])
    elements = np.broadcast_to(starts[:, None, ARM:], (len(starts), w, starts.shape[1] - ARM))
    return np.concatenate([arm, elements], axis=-1)


def window_returns(kind: str, eps: float, paths: np.ndarray, subgoals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(per-step reward summed over the window [N], reward at the window's last step [N])."""
    r = np.asarray(low_reward(kind, eps, jnp.asarray(paths), jnp.asarray(subgoals)[:, None]))  # [N, w]
    return r.sum(axis=1), r[:, -1]


def arm_pull(states: np.ndarray, subgoals: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """[N]: each action's arm component along the unit direction from the state's arm pose to the subgoal's."""
    direction = subgoals[:, :ARM] - states[:, :ARM]
    unit = direction / np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-6)
    return (actions[:, :ARM] * unit).sum(axis=1)


def pull_pairs(states: np.ndarray, actions: np.ndarray, lengths: np.ndarray, w: int, stride: int, still: float,
               eps: float, offsets=(0, 10, 20)) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(states [N, S], subgoals [N, S], demo actions [N, A], window class [N]: 0 transit, 1 under way, 2 moved) at
    `offsets` steps into every window."""
    pairs = [(i, t, k) for i, t in window_starts(lengths, w, stride) for k in offsets]
    change = np.asarray([np.linalg.norm(states[i, t + w, ARM:] - states[i, t, ARM:]) for i, t, _ in pairs])
    cls = np.where(change < still, 0, np.where(change < eps, 1, 2))
    return (np.asarray([states[i, t + k] for i, t, k in pairs]), np.asarray([states[i, t + w] for i, t, _ in pairs]),
            np.asarray([actions[i, t + k] for i, t, k in pairs]), cls)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default=".data/play_closed384.npz", help="play data .npz")
    p.add_argument("--window", type=int, default=30, help="W: steps from a window's start to its subgoal")
    p.add_argument("--reach", type=int, default=10, help="steps in which hover reaches the subgoal's arm pose")
    p.add_argument("--stride", type=int, default=10, help="steps between window starts")
    p.add_argument("--eps", type=float, default=BONUS_THRESH, help="the reward's element completion threshold")
    p.add_argument("--policy", action="append", default=[], help="PATH[:LABEL] of a hierarchical checkpoint")
    args = p.parse_args()
    d = np.load(args.data)
    starts, demo = windows(d["states"], d["lengths"], args.window, args.stride)
    subgoals = demo[:, -1]
    hover = hover_paths(starts, subgoals, args.window, args.reach)
    change = np.linalg.norm(subgoals[:, ARM:] - starts[:, ARM:], axis=-1)
    classes = {"still": change < STILL, "small": (change >= STILL) & (change < args.eps), "moved": change >= args.eps}
    print(f"{len(starts)} windows of {args.window} steps from {len(d['lengths'])} demos; the scene elements move "
          f"< {STILL} in {100 * classes['still'].mean():.0f} % of them (transit), {STILL}-{args.eps} in "
          f"{100 * classes['small'].mean():.0f} % (manipulation under way, within eps of the subgoal without it), "
          f">= eps in {100 * classes['moved'].mean():.0f} %; hover reaches the arm pose in {args.reach} steps")
    print("| reward | demo: per-step sum | hover: per-step sum | hover > demo (windows) | demo: last step | "
          "hover: last step | demo / hover per-step sum: still | small | moved |")
    print("|---|---|---|---|---|---|---|---|---|")
    for kind in LOW_REWARDS:
        d_sum, d_last = window_returns(kind, args.eps, demo, subgoals)
        h_sum, h_last = window_returns(kind, args.eps, hover, subgoals)
        by_class = " | ".join(f"{d_sum[m].mean():.2f} / {h_sum[m].mean():.2f}" for m in classes.values())
        print(f"| {kind} | {d_sum.mean():.2f} | {h_sum.mean():.2f} | {100 * (h_sum > d_sum).mean():.0f} % | "
              f"{d_last.mean():.2f} | {h_last.mean():.2f} | {by_class} |")
    if args.policy:
        from experiments.common import load_policy
        from rpl_jax.networks import policy_apply

        st, gs, acts, cls = pull_pairs(d["states"], d["actions"], d["lengths"], args.window, args.stride, STILL,
                                       args.eps)
        print(f"\n{len(st)} (state, subgoal) pairs; arm pull toward the subgoal's arm pose (mean action "
              "component), by window class:")
        print("| actions | transit | under way | moved |\n|---|---|---|---|")
        pulls = {"demos": arm_pull(st, gs, acts)}
        for spec in args.policy:
            path, _, label = spec.partition(":")
            params, _ = load_policy(path)
            mean, _ = jax.jit(lambda s, g, p=params: policy_apply(p.low, s, g))(jnp.asarray(st), jnp.asarray(gs))
            pulls[label or path] = arm_pull(st, gs, np.asarray(mean))
        for name, pull in pulls.items():
            print(f"| {name} | " + " | ".join(f"{pull[cls == j].mean():.3f}" for j in range(3)) + " |")

if __name__ == "__main__":
    main()
