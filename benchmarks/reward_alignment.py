"""Does the low level's subgoal reward prefer imitating the demos to hovering? A CPU analysis on play data.

    python -m benchmarks.reward_alignment --data .data/play_closed384.npz

For every window of W steps in the play demos (start t, subgoal g = s_{t+W}, as the relay high level
commands a state ~W steps ahead), the per-step low-level reward (`rrf.low_reward`, summed over the window as RRF
sums it) is computed for two behaviours:
  demo:  the demo's own states s_{t+1..t+W} (what relay imitation taught the low level to do);
  hover: the arm moves to g's arm pose in `--reach` steps (straight line in joint space) and holds it, while every
         scene element stays where it was at t (no manipulation at all).
If hover earns more than demo, fine-tuning on that reward pays the low level to stop manipulating: the decline of
task success under a rising low-level reward seen on the GPU (BENCHMARKS.md). The same numbers for a reward paid
only at the window's last step show whether that variant would rank the two the other way.
"""

from __future__ import annotations

import argparse

import jax.numpy as jnp
import numpy as np

from rpl_jax.goals import BONUS_THRESH
from rpl_jax.rrf import LOW_REWARDS, low_reward

ARM = 9  # qpos[0:9]: 7 arm joints and 2 fingers; the rest are the scene elements
STILL = 0.02  # element change in a window below which nothing is being manipulated


def windows(states: np.ndarray, lengths: np.ndarray, w: int, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """(starts s_t [N, S], demo states s_{t+1..t+w} [N, w, S]) of every window inside a demo."""
    starts, paths = [], []
    for s, n in zip(states, lengths):
        for t in range(0, int(n) - w, stride):
            starts.append(s[t])
            paths.append(s[t + 1: t + w + 1])
    return np.asarray(starts), np.asarray(paths)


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


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default=".data/play_closed384.npz")
    p.add_argument("--window", type=int, default=30)
    p.add_argument("--reach", type=int, default=10)
    p.add_argument("--stride", type=int, default=10)
    p.add_argument("--eps", type=float, default=BONUS_THRESH)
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

if __name__ == "__main__":
    main()
