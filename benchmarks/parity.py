"""Parity of the kitchen models with FrankaKitchen-v1 (C MuJoCo on the same MjModel as KitchenEnv; noise 0).

    python -m benchmarks.parity [--demos 16]

Settings span model (the edited scene, the stock scene) x timestep (0.008, 0.004, 0.002) x solver iterations.
`--demos N` also replays N scripted play demos (`play_generation.generate_play_data`, made on the edited model, or with
`--demo-scene stock` on the stock one) open loop under each setting and reports the fraction of their elements done
at the end (observation noise as the env's).

Feeds the same action sequences (smooth random actions of several seeds, and closed-loop scripted pushes into the
microwave handle, the slide door and the kettle, recorded on the stock model) to FrankaKitchen-v1 and to our model
at several physics settings, and prints the max |qpos error| over each rollout for robot and object joints. The
MJX step agrees with C MuJoCo on the same model to float32 precision (tests/test_env.py; on the GPU see
env_throughput's mjx_vs_c check), so these numbers hold for KitchenEnv.
"""

from __future__ import annotations

import argparse

import numpy as np

from rpl_jax import kitchen_c, kitchen_model

SETTINGS = {
    "reference physics (0.002x40, newton 100/50)": kitchen_model.KitchenModelConfig(
        timestep=0.002, iterations=100, ls_iterations=50),
    "0.004x20, newton 4/8": kitchen_model.KitchenModelConfig(timestep=0.004),
    "default 0.008x10, newton 4/8, condim <= 3": kitchen_model.KitchenModelConfig(),
    "0.008x10, newton 2/4": kitchen_model.KitchenModelConfig(iterations=2, ls_iterations=4),
    "0.016x5, newton 4/8": kitchen_model.KitchenModelConfig(timestep=0.016),
    "0.008x10, newton 4/8, stock condim": kitchen_model.KitchenModelConfig(max_condim=None),
    "default, elliptic cone": kitchen_model.KitchenModelConfig(cone="elliptic"),
    "0.008x10, newton 3/6": kitchen_model.KitchenModelConfig(iterations=3, ls_iterations=6),
    "0.008x10, newton 8/16": kitchen_model.KitchenModelConfig(iterations=8, ls_iterations=16),
    "0.002x40, newton 4/8": kitchen_model.KitchenModelConfig(timestep=0.002),
    "stock scene, reference physics": kitchen_model.KitchenModelConfig(scene="stock", timestep=0.002, iterations=100,
                                                                       ls_iterations=50),
    "stock scene, 0.004x20, newton 100/50": kitchen_model.KitchenModelConfig(scene="stock", timestep=0.004,
                                                                             iterations=100, ls_iterations=50),
    "stock scene, 0.008x10, newton 100/50": kitchen_model.KitchenModelConfig(scene="stock", iterations=100,
                                                                             ls_iterations=50),
    "stock scene, 0.008x10, newton 8/16": kitchen_model.KitchenModelConfig(scene="stock", iterations=8,
                                                                           ls_iterations=16),
    "stock scene, 0.004x20, newton 8/16": kitchen_model.KitchenModelConfig(scene="stock", timestep=0.004,
                                                                           iterations=8, ls_iterations=16),
    "stock scene, 0.016x5, newton 8/16": kitchen_model.KitchenModelConfig(scene="stock", timestep=0.016,
                                                                          iterations=8, ls_iterations=16),
    "stock scene, 0.008x10, newton 4/8": kitchen_model.KitchenModelConfig(scene="stock", iterations=4,
                                                                          ls_iterations=8),
    "stock scene, 0.008x10, cg 16/16": kitchen_model.KitchenModelConfig(scene="stock", solver="cg", iterations=16,
                                                                        ls_iterations=16),
}


def demo_elements(model, data) -> float:
    """Fraction of the demos' goal elements done at the end of an open-loop replay of their actions in `model`."""
    from rpl_jax import kitchen_rules as KR
    from rpl_jax import scripted

    done_n = total = 0
    for i in range(data.num):
        n = int(data.lengths[i])
        sim = kitchen_c.CKitchen(model, robot_noise_ratio=0.01, object_noise_ratio=0.0005, seed=i)
        done = scripted.element_done(sim.rollout(np.asarray(data.actions[i, :n])))
        for e in data.sequences[i]:
            done_n += int(done[-1, KR.ELEMENTS.index(e)])
            total += 1
    return done_n / max(total, 1)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--settings", default=";".join(SETTINGS), help="semicolon-separated labels of SETTINGS")
    p.add_argument("--demos", type=int, default=0, help="also replay this many scripted demos under each setting")
    p.add_argument("--demo-scene", default="edited", choices=("edited", "stock"),
                   help="the model the demos are made on (scripted.SCENES)")
    p.add_argument("--no-sequences", action="store_true", help="skip the free-motion and push sequences")
    args = p.parse_args()
    labels = args.settings.split(";")
    bad = [x for x in labels if x not in SETTINGS]
    if bad:
        raise SystemExit(f"unknown setting(s) {bad}; valid: {list(SETTINGS)}")
    settings = {k: SETTINGS[k] for k in labels}
    sequences = {} if args.no_sequences else {
        f"random seed {s}": kitchen_c.smooth_random_actions(s, 100, scale=0.3) for s in range(10)}
    if not args.no_sequences:
        sequences.update({f"push {n}": kitchen_c.scripted_contact_actions(n, 150)
                          for n in ("microwave", "slide", "kettle")})
    ref = kitchen_c.make_reference_env() if sequences else None
    refs = {k: kitchen_c.reference_rollout(ref, a) for k, a in sequences.items()}
    print("| sequence | " + " | ".join(settings) + " |")
    print("|---|" + "---|" * len(settings))
    models = {k: kitchen_model.build_model(c) for k, c in settings.items()}
    for name, actions in sequences.items():
        cells = []
        for label, model in models.items():
            q = kitchen_c.CKitchen(model).rollout(actions)
            err = np.abs(q - refs[name])
            cells.append(f"{err[:, :9].max():.3f} / {err[:, 9:].max():.3f}")
        print(f"| {name} | " + " | ".join(cells) + " |", flush=True)
    if args.demos > 0:
        from rpl_jax import play_generation

        data, _ = play_generation.generate_play_data(args.demos, 0, max_tries=3, scene=args.demo_scene)
        cells = [f"{demo_elements(model, data):.3f}" for model in models.values()]
        print(f"| {data.num} scripted demos made on the {args.demo_scene} model: elements done, open loop | "
              + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
