"""RIL policies (the main job's imitation, seed 0) evaluated in C MuJoCo at several physics settings and in FrankaKitchen-v1
itself, with experiments.evaluate's key use. Run from the repository root: PYTHONPATH=. python results/transfer_frankakitchen/ril_by_physics.py OUT.json
(the RIL cache entries and play files named below are what `experiments.rpl` and `make_play_data` make)."""
import json, sys, time
import jax
from experiments import common, datasets
from experiments.evaluation import evaluate_policy
from rpl_jax import kitchen_rules as KR, play_data
from rpl_jax.env_mjx import KitchenConfig
from rpl_jax.kitchen_model import KitchenModelConfig as KMC

goal = KR.parse_goal("microwave,kettle,light,slider")
cases = {
    "stock": ("/root/.cache/rpl_jax/ril/scripted-v2+stock-seed0-n399-337f3f19a3-3bd7bf84285d/checkpoints", "runs/play400_stock.npz",
              [("stock 0.008x10 8/16", KMC(scene="stock", iterations=8, ls_iterations=16), "c"),
               ("stock 0.004x20 8/16", KMC(scene="stock", timestep=0.004, iterations=8, ls_iterations=16), "c"),
               ("stock 0.002x40 100/50 (reference physics, our loop)", KMC(scene="stock", timestep=0.002, iterations=100, ls_iterations=50), "c")]),
    "edited": ("/root/.cache/rpl_jax/ril/scripted-v2-seed0-n400-d8f1ae0596-3bd7bf84285d/checkpoints", "/root/.cache/rpl_jax/play_data/scripted-v2-seed0-num400.npz",
               [("edited default", KMC(), "c"), ("FrankaKitchen-v1 itself", KMC(), "reference")]),
}
out = []
for name, (ckpt, data, settings) in cases.items():
    params, _ = common.load_policy(ckpt)
    goals = datasets.make_goals([goal], play_data.load_play_data(data), "play")
    for label, model, physics in settings:
        env = common.kitchen_env(KitchenConfig(model=model))
        succ, comp, t0 = [], [], time.time()
        for s in range(2):
            ev = evaluate_policy(env, params, jax.random.fold_in(jax.random.PRNGKey(0), s), goals, 50, physics)
            succ.append(100 * float(ev["eval/mean_success"])); comp.append(float(ev["eval/mean_step_completion"]))
        row = {"ril": name, "physics": label, "success": succ, "step_completion": comp, "seconds": time.time() - t0}
        print(json.dumps(row), flush=True); out.append(row)
json.dump(out, open(sys.argv[1], "w"), indent=1)
