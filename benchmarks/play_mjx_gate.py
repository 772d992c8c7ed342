"""Scripted play under the training physics: replay C-MuJoCo-gated demos open loop in KitchenEnv (MJX).

    python -m benchmarks.play_mjx_gate --num 23 --out play_mjx_gate.json

Generates `--num` demos (spread over the 23 sequences) with `scripted.generate_play_data` (C MuJoCo gate), replays
each demo's recorded actions in KitchenEnv from env.reset (vmapped over demos, one jitted lax.scan), and reports the
fraction that still completes its four elements in order, and per element how often the element a demo manipulates
is done at the end in MJX. On a CPU this is slow (MJX ~0.1-1 s per batched env step): keep --num small.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from rpl_jax import goals as G
from rpl_jax import scripted
from rpl_jax.env_mjx import KitchenEnv


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--num", type=int, default=23)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="play_mjx_gate.json")
    args = p.parse_args()
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)  # before the run, not after it
    data, report = scripted.generate_play_data(args.num, args.seed, max_tries=3)
    env = KitchenEnv()

    def rollout(key, acts):
        def body(state, a):
            state = env.step(state, a)
            return state, state.data.qpos

        return jax.lax.scan(body, env.reset(key), acts)[1]

    t0 = time.time()
    keys = jax.random.split(jax.random.PRNGKey(args.seed), data.num)
    qpos = np.asarray(jax.jit(jax.vmap(rollout))(keys, jnp.asarray(data.actions)))
    seconds = time.time() - t0
    kept, element_ok = [], {e: [0, 0] for e in G.ELEMENTS}
    for i in range(data.num):
        n = int(data.lengths[i])
        done = scripted.element_done(qpos[i, :n])
        kept.append(scripted.completed_in_order(done, tuple(data.sequences[i])))
        for e in data.sequences[i]:
            element_ok[e][0] += int(done[-1, G.ELEMENTS.index(e)])
            element_ok[e][1] += 1
    out = {"c_gate_kept": report["kept"], "c_gate_generated": report["generated"], "mjx_replayed": data.num,
           "mjx_kept": int(np.sum(kept)), "mjx_kept_fraction": float(np.mean(kept)),
           "element_done_at_end_in_mjx": {e: f"{a}/{b}" for e, (a, b) in element_ok.items()},
           "mjx_seconds": seconds, "device": jax.devices()[0].device_kind}
    print(json.dumps(out, indent=1))
    with open(args.out, "w") as f:
        json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
