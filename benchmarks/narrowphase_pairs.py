"""Which geom pairs reach the narrowphase of a kitchen model, and which of them ever touch (C MuJoCo, no GPU).

    python -m benchmarks.narrowphase_pairs --scene stock --play runs/play400_stock.npz --states 1500 \
        --random-poses 20000 --out pairs.json

MuJoCo Warp's broadphase (`nxn`, its default filter: bounding sphere, then oriented boxes) hands each pair that
passes to a narrowphase kernel of that pair's geom types; the mesh-mesh pairs run GJK/EPA on the meshes' hulls,
the dearest kernel of the stock scene's step (BENCHMARKS.md, "Where the stock step's time goes"). This replays the
same two tests in numpy on play-demo states (qpos set, velocities zero, `mj_forward`), counts per state the pairs
that pass, by geom types and by body pair, and next to each the states where the pair is in contact (C MuJoCo's
own collision). `--random-poses` samples the arm's seven joints uniformly within their limits and reports which
pairs of the Panda's links (and fingers) penetrate: a pair that never does cannot touch, so excluding it from
collision leaves the physics as it is.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import time

import mujoco
import numpy as np

from rpl_jax import kitchen_model
from rpl_jax import kitchen_rules as KR

ARM_BODIES = tuple(f"panda0_link{i}" for i in range(8)) + ("panda0_leftfinger", "panda0_rightfinger")


def _obb_overlap(ca, ra, ha, cb, rb, hb, margin: float) -> bool:
    """Separating-axis test of two oriented boxes (centres, rotation matrices with the box axes as columns,
    half sizes), `margin` added to the separation."""
    t = cb - ca
    axes = [ra[:, k] for k in range(3)] + [rb[:, k] for k in range(3)]
    axes += [np.cross(ra[:, a], rb[:, b]) for a in range(3) for b in range(3)]
    for ax in axes:
        n = np.linalg.norm(ax)
        if n < 1e-9:
            continue
        ax = ax / n
        if abs(t @ ax) > np.sum(ha * np.abs(ra.T @ ax)) + np.sum(hb * np.abs(rb.T @ ax)) + margin:
            return False
    return True


def passing_pairs(model: mujoco.MjModel, data: mujoco.MjData, pairs: np.ndarray) -> list[tuple[int, int]]:
    """The pairs of `pairs` whose bounding spheres and oriented boxes overlap in `data` (after mj_forward)."""
    gi, gj = pairs[:, 0], pairs[:, 1]
    margin = model.geom_margin[gi] + model.geom_margin[gj]
    dist = np.linalg.norm(data.geom_xpos[gi] - data.geom_xpos[gj], axis=1)
    out = []
    for p in np.flatnonzero(dist < model.geom_rbound[gi] + model.geom_rbound[gj] + margin):
        a, b = int(gi[p]), int(gj[p])
        ra, rb = data.geom_xmat[a].reshape(3, 3), data.geom_xmat[b].reshape(3, 3)
        ca = data.geom_xpos[a] + ra @ model.geom_aabb[a, :3]
        cb = data.geom_xpos[b] + rb @ model.geom_aabb[b, :3]
        if _obb_overlap(ca, ra, model.geom_aabb[a, 3:], cb, rb, model.geom_aabb[b, 3:], float(margin[p])):
            out.append((a, b))
    return out


def _type(model, g) -> str:
    return mujoco.mjtGeom(model.geom_type[g]).name.removeprefix("mjGEOM_").lower()


def _bodies(model, a, b) -> str:
    return " -- ".join(sorted((model.body(model.geom_bodyid[a]).name, model.body(model.geom_bodyid[b]).name)))


def state_report(model: mujoco.MjModel, qpos: np.ndarray) -> dict:
    """Per state of `qpos` [N, nq]: pairs passing the broadphase by geom types and by body pair, and contacts."""
    data, pairs = mujoco.MjData(model), kitchen_model.geom_pairs(model)
    by_type, by_body, touching = collections.Counter(), collections.Counter(), collections.Counter()
    for q in qpos:
        data.qpos[:], data.qvel[:] = q, 0.0
        mujoco.mj_forward(model, data)
        for a, b in passing_pairs(model, data, pairs):
            by_type[" -- ".join(sorted((_type(model, a), _type(model, b))))] += 1
            by_body[_bodies(model, a, b)] += 1
        for key in {_bodies(model, c.geom1, c.geom2) for c in data.contact[:data.ncon]}:
            touching[key] += 1
    n = max(len(qpos), 1)
    return {"states": len(qpos), "candidate_pairs": len(pairs),
            "passing_per_state": sum(by_type.values()) / n,
            "by_geom_types": {k: v / n for k, v in by_type.most_common()},
            "by_body_pair": {k: {"passing": v / n, "in_contact": touching[k] / n} for k, v in by_body.most_common()}}


def self_penetration(model: mujoco.MjModel, poses: int, seed: int) -> dict[str, float]:
    """Fraction of `poses` uniformly random arm poses (joints within limits, fingers anywhere in their range) in
    which each pair of ARM_BODIES penetrates; pairs that never do are absent."""
    data, rng = mujoco.MjData(model), np.random.default_rng(seed)
    ids = {model.body(b).id: b for b in ARM_BODIES}
    lo, hi = model.jnt_range[:9, 0], model.jnt_range[:9, 1]
    count = collections.Counter()
    for _ in range(poses):
        data.qpos[:] = model.qpos0
        data.qpos[:9] = rng.uniform(lo, hi)
        mujoco.mj_forward(model, data)
        seen = set()
        for c in data.contact[:data.ncon]:
            b1, b2 = model.geom_bodyid[c.geom1], model.geom_bodyid[c.geom2]
            if b1 in ids and b2 in ids and c.dist < 0:
                seen.add(" -- ".join(sorted((ids[b1], ids[b2]))))
        count.update(seen)
    return {k: v / max(poses, 1) for k, v in sorted(count.items())}


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", default="stock", choices=list(kitchen_model.SCENES), help="kitchen model")
    p.add_argument("--play", default=None, help="play data .npz for the states (default: FrankaKitchen-v1's start)")
    p.add_argument("--states", type=int, default=1500, help="demo states sampled from the play data")
    p.add_argument("--random-poses", type=int, default=0,
                   help="random arm poses checked for link-link penetration (0: none)")
    p.add_argument("--seed", type=int, default=0, help="seed of the state sample and the random poses")
    p.add_argument("--top", type=int, default=12, help="body pairs printed")
    p.add_argument("--out", default=None, help="JSON file")
    args = p.parse_args(argv)
    model = kitchen_model.build_model(kitchen_model.KitchenModelConfig(scene=args.scene))
    rng = np.random.default_rng(args.seed)
    if args.play:
        from rpl_jax.play_data import load_play_data

        data = load_play_data(args.play)
        states, lengths = np.asarray(data.states), np.asarray(data.lengths)
        demo = rng.integers(0, states.shape[0], args.states)
        qpos = states[demo, (rng.random(args.states) * lengths[demo]).astype(int), :model.nq]
    else:
        qpos = np.asarray(KR.INIT_QPOS)[None]
    from experiments.common import git_commit

    report = {"command": " ".join(["python -m benchmarks.narrowphase_pairs"] + (argv if argv is not None else
                                                                              sys.argv[1:])),
              "commit": git_commit(), "date": time.strftime("%Y-%m-%d"), "scene": args.scene, "play": args.play,
              **state_report(model, qpos.astype(np.float64))}
    print(f"{report['states']} states, {report['candidate_pairs']} candidate pairs, "
          f"{report['passing_per_state']:.2f} pass the broadphase per state")
    print("by geom types:", {k: round(v, 2) for k, v in list(report["by_geom_types"].items())[:8]})
    for k, v in list(report["by_body_pair"].items())[:args.top]:
        print(f"  {v['passing']:.3f} passing, {v['in_contact']:.3f} in contact: {k}")
    if args.random_poses:
        report["self_penetration"] = self_penetration(model, args.random_poses, args.seed)
        print(f"arm pairs penetrating in {args.random_poses} random poses:", report["self_penetration"])
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=1)
    return report


if __name__ == "__main__":
    main()
