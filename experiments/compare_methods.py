"""What a method of `experiments.compare` is and how it trains: the registry (`Method`, `METHODS`, `FIG5`,
`ABLATIONS`, `WINDOWS`), the `Runner` each method builds for one seed (`build_runner`) over the `Context` its
seeds share (env, goals, relay data, the imitation initialisations trained once), and the goal-batched
evaluations in MJX and C MuJoCo (`evaluation.make_goal_eval`, `evaluation.make_goal_eval_c`).

Kept apart from the command (`compare`: its config, resuming and training loop) so that the benchmarks and tests
build the same runners; no command module is imported here, so `config` (a `compare.CompareConfig`) is typed
`Any`."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any

from experiments import xla_flags  # noqa: F401 (sets XLA_FLAGS before jax's backend starts)

import jax
import numpy as np

from experiments.training import train_imitation
from rpl_jax import baselines as BL
from rpl_jax import c_rollout
from rpl_jax import kitchen_rules as KR
from rpl_jax import train
from rpl_jax.networks import init_hierarchical
from rpl_jax.relabel import make_relay_data
from rpl_jax.rollout import flat_rollout, hierarchical_rollout
from rpl_jax.rrf import LOW_REWARDS, make_rrf
from rpl_jax.rrf_store import restored_state, stored_state
from rpl_jax.rrf import rollout_key as rrf_rollout_key


@dataclasses.dataclass(frozen=True)
class Method:
    """One entry of the comparison.

    Attributes:
      kind: "rpl" (imitation -> RRF), "flat", "oracle", "hrl" (HIRO / pre-train-low) or "nearest".
      label: what the table calls it.
      imitation: the `ril` method of the initialisation ("ril", "gcbc", "gcbc_relabel"; "" none).
      variant: RRF / flat variant.
      low_reward: RRF low-level reward (None: the shared --low-reward).
      low_reward_timing: when it is paid (None: the shared --low-reward-timing).
      window: W_l of imitation and H of fine-tuning (None: --data.w-low and --high-period).
      relabel: flat DAPG demo tuples relabelled (GCBC) or with the demo's final state (BC).
      relative_goals, finetune: `baselines.HRLConfig` fields.
      high_rollout: `RRFConfig.high_rollout` of a relay method (None: the shared --high-rollout).
    """

    kind: str
    label: str
    imitation: str = "ril"
    variant: str = "npg"
    low_reward: str | None = None
    low_reward_timing: str | None = None
    window: int | None = None
    relabel: bool = True
    relative_goals: bool = False
    finetune: str = "both"
    high_rollout: str | None = None


WINDOWS = (15, 30, 60, 120)
METHODS: dict[str, Method] = {
    "rpl_npg": Method("rpl", "NPG-RPL"),
    "rpl_dapg": Method("rpl", "DAPG-RPL", variant="dapg"),
    "rpl_iril": Method("rpl", "IRIL-RPL", variant="iril"),
    "bc_npg": Method("flat", "BC + NPG", imitation="gcbc", relabel=False),
    "gcbc_npg": Method("flat", "GCBC + NPG", imitation="gcbc_relabel"),
    "dapg_bc": Method("flat", "DAPG-BC", imitation="gcbc", variant="dapg", relabel=False),
    "dapg_gcbc": Method("flat", "DAPG-GCBC", imitation="gcbc_relabel", variant="dapg"),
    "oracle": Method("oracle", "oracle segmentation + RRF", imitation="oracle"),
    "hiro": Method("hrl", "HIRO (NPG, from scratch)", imitation="", relative_goals=True, finetune="both"),
    "pretrain_low": Method("hrl", "pre-train low level", relative_goals=False, finetune="high"),
    "nearest": Method("nearest", "nearest neighbour (open loop)", imitation=""),
    **{f"rpl_w{w}": Method("rpl", f"NPG-RPL, W_l = {w}", window=w) for w in WINDOWS},
    **{f"rpl_{r}": Method("rpl", f"NPG-RPL, {r} reward", low_reward=r) for r in LOW_REWARDS},
    "rpl_sparse_end": Method("rpl", "NPG-RPL, sparse reward at segment ends", low_reward="sparse",
                             low_reward_timing="segment_end"),
}
# Our departure (not in the paper): the fixed high level proposes its mean subgoal in the training rollouts.
METHODS.update({f"{n}_high_mean": dataclasses.replace(METHODS[n], label=f"{METHODS[n].label}, high-level mean in "
                                                      "rollouts", high_rollout="mean")
                for n in ("rpl_npg", "rpl_dapg", "rpl_iril")})
FIG5 = ("rpl_npg", "rpl_dapg", "rpl_iril", "bc_npg", "gcbc_npg", "dapg_bc", "dapg_gcbc", "oracle", "hiro",
        "pretrain_low", "nearest")
ABLATIONS = tuple(f"rpl_w{w}" for w in WINDOWS) + tuple(f"rpl_{r}" for r in LOW_REWARDS) + ("rpl_sparse_end",)


# ---------------------------------------------------------------------------------------------- runners


@dataclasses.dataclass
class Runner:
    """One method on K goals and one seed.

    Attributes:
      states: training states [K] (None: nothing is trained).
      iteration: one goal's (state, key) -> (state, metrics), or None.
      policy: states -> what `rollout` acts with, [K] leading axis.
      rollout: (policy of one goal, key, goal [R]) -> deterministic `Rollout`.
      train_success: the metric of the training rollouts' success.
      info: what to report about the run (e.g. the oracle period).
      update: (state, rollout, key) -> (state, metrics): `iteration` after its rollout, given the same
        iteration key (the C MuJoCo path).
      roll_key: iteration key -> the key `iteration` makes its rollout with.
      act: `c_rollout`'s act function of the deterministic rollout (C MuJoCo evaluation), jitted (numpy for
        the replay), or None.
      sample_of: params -> one world's sampling act (`c_rollout.sample_step`'s act_of; None: the relay policy's).
      high_period: the rollouts' H (0: a flat policy).
      high_mean: the relay high level proposes its mean in the training rollouts (`RRFConfig.high_rollout`).
      store: states -> what a checkpoint keeps of them (what init rebuilds identically from the same data left
        out: `rrf_store.stored_state`'s rule).
      restore: (stored, init's states) -> the states `store` was given.
    """

    states: Any
    iteration: Callable | None
    policy: Callable
    rollout: Callable
    train_success: str = ""
    info: dict = dataclasses.field(default_factory=dict)
    update: Callable | None = None
    roll_key: Callable = BL.rollout_key
    act: Callable | None = None
    sample_of: Callable | None = None
    high_period: int = 0
    high_mean: bool = False
    store: Callable = lambda states: states  # noqa: E731
    restore: Callable = lambda stored, fresh: stored  # noqa: E731


class Context:
    """What the runners share within one `main`: env, goals, data, and the imitation initialisations."""

    def __init__(self, config: Any, env: Any, goals: KR.Goal, relay, play, log=print):
        self.config, self.env, self.goals, self.play, self.log = config, env, goals, play, log
        self._relay = {config.data.w_low: relay}
        self._imitation: dict = {}
        self.programs: dict = {}  # method -> (jitted chunk or None, jitted evaluation), shared by the seeds

    @property
    def imitations(self) -> dict:
        """The imitation initialisations trained so far: {(method, seed, W_l): params (oracle: (params, data))}."""
        return dict(self._imitation)

    def relay(self, w_low: int | None = None):
        w = self.config.data.w_low if w_low is None else w_low
        if w not in self._relay:
            p = self.play
            self._relay[w] = make_relay_data(p.states, p.actions, p.lengths, w_low=w, w_high=self.config.data.w_high)
        return self._relay[w]

    def imitation(self, method: str, seed: int, w_low: int | None = None):
        """The imitation policy of (method, seed, W_l), trained on first use."""
        key = (method, seed, self.config.data.w_low if w_low is None else w_low)
        if key not in self._imitation:
            c = self.config
            t0 = time.time()
            k = jax.random.fold_in(jax.random.PRNGKey(seed), 11)
            if method == "oracle":
                data = BL.make_oracle_data(self.relay(w_low), c.oracle_threshold)
                init, train_chunk = BL.make_oracle_ril(c.ril.decaying_over(c.imitation_steps), c.policy)
                chunk = jax.jit(train_chunk, static_argnames="num_steps", donate_argnums=0)
                k_init, k_train = jax.random.split(k)
                state, done = jax.jit(init)(k_init, data), 0
                while done < c.imitation_steps:
                    n = min(c.imitation_chunk_steps, c.imitation_steps - done)
                    state, _ = chunk(state, data, jax.random.fold_in(k_train, done), num_steps=n)
                    done += n
                self._imitation[key] = (state.params, data)
            else:
                params, _ = train_imitation(dataclasses.replace(c.ril, method=method), c.policy, self.relay(w_low), k,
                                            c.imitation_steps, c.imitation_chunk_steps, progress=c.progress)
                self._imitation[key] = params
            self.log(f"imitation {method} (seed {seed}, W_l {key[2]}): {time.time() - t0:.0f}s")
        return self._imitation[key]


def _stack_inits(init, key: jax.Array, goals: KR.Goal, *args) -> Any:
    """K states init(fold_in(key, k), *args, goal=goal k), stacked (as train.init_goals)."""
    k = goals.state.shape[0]
    return train.stack_trees([init(jax.random.fold_in(key, i), *args, goal=train.index_tree(goals, i))
                              for i in range(k)])


def build_runner(name: str, ctx: Context, seed: int) -> Runner:
    """The `Runner` of method `name` for one seed (trains its imitation initialisation if not done yet)."""
    m, c, env = METHODS[name], ctx.config, ctx.env
    t_len = c.rrf.num_steps
    key = jax.random.fold_in(jax.random.PRNGKey(seed), 1)

    def hierarchical(h):
        return lambda p, k, g: hierarchical_rollout(env, p, k, g, t_len, h, deterministic=True)

    if m.kind in ("rpl", "oracle"):
        h = m.window or c.rrf.high_period
        low_reward = m.low_reward or c.rrf.low_reward
        timing = m.low_reward_timing or c.rrf.low_reward_timing
        if m.kind == "oracle":
            params, odata = ctx.imitation("oracle", seed)
            h = BL.oracle_period(odata, t_len)
            relay = None
        else:
            params, relay = ctx.imitation("ril", seed, m.window), ctx.relay(m.window)
        rrf_config = dataclasses.replace(c.rrf, variant=m.variant, finetune="low", low_reward=low_reward,
                                         low_reward_timing=timing, high_period=h, w_low=None, w_high=None,
                                         high_rollout=m.high_rollout or c.rrf.high_rollout)
        init, iteration, update = make_rrf(env, rrf_config)
        states = _stack_inits(init, key, ctx.goals, params, relay if rrf_config.uses_demos else None)
        return Runner(states, iteration, lambda s: s.params, hierarchical(h), "rrf/success", {"high_period": h},
                      update=update, roll_key=rrf_rollout_key, act=jax.jit(c_rollout.policy_step(True, h)),
                      high_period=h, high_mean=rrf_config.high_rollout == "mean",
                      store=lambda s: stored_state(s, rrf_config),
                      restore=lambda s, fresh: restored_state(s, fresh, rrf_config))
    if m.kind == "flat":
        params = ctx.imitation(m.imitation, seed)
        flat_config = BL.FlatConfig(variant=m.variant, relabel=m.relabel, reward=c.flat_reward, eps=c.rrf.eps,
                                    num_rollouts=c.rrf.num_rollouts, num_steps=t_len, npg=c.rrf.npg,
                                    demo_batch_size=c.rrf.demo_batch_size, finetune_log_std=c.flat_log_std)
        init, iteration, update = BL.make_flat_finetune(env, flat_config)
        relay = ctx.relay() if m.variant == "dapg" else None
        states = _stack_inits(init, key, ctx.goals, params, relay)
        return Runner(states, iteration, lambda s: s.params,
                      lambda p, k, g: flat_rollout(env, p, k, g, t_len, deterministic=True), "flat/success",
                      update=update, act=jax.jit(c_rollout.policy_step(False)),
                      sample_of=lambda p: BL.act_fn("flat", p), store=BL.stored_flat_state,
                      restore=BL.restored_flat_state)
    if m.kind == "hrl":
        h = c.hiro_period if m.relative_goals else c.rrf.high_period
        if m.imitation:
            params = BL.pretrain_low_params(jax.random.fold_in(key, 7), ctx.imitation(m.imitation, seed))
        else:
            params = init_hierarchical(jax.random.fold_in(key, 7), c.policy)
        hrl_config = BL.HRLConfig(relative_goals=m.relative_goals, finetune=m.finetune,
                                  low_reward=c.hiro_low_reward if m.relative_goals else c.rrf.low_reward,
                                  high_reward=c.rrf.high_reward, eps=c.rrf.eps, num_rollouts=c.rrf.num_rollouts,
                                  num_steps=t_len, high_period=h, npg=c.rrf.npg, npg_high=c.rrf.npg_high)
        init, iteration, update = BL.make_hrl(env, hrl_config)
        states = _stack_inits(init, key, ctx.goals, params)
        rel = m.relative_goals
        kind = "relative" if rel else "hierarchical"
        return Runner(states, iteration, lambda s: s.params,
                      lambda p, k, g: BL.hrl_rollout(env, p, k, g, t_len, h, rel, deterministic=True),
                      "hrl/success", {"high_period": h}, update=update,
                      act=jax.jit(c_rollout.mean_step(lambda p: BL.act_fn(kind, p, h, deterministic=True))),
                      sample_of=lambda p: BL.act_fn(kind, p, h), high_period=h)
    if m.kind == "nearest":
        relay = ctx.relay()
        actions, index = jax.jit(jax.vmap(lambda g: BL.nearest_neighbour_actions(relay, g)))(ctx.goals)
        return Runner(None, None, lambda s: actions,
                      lambda a, k, g: BL.replay_rollout(env, a, k, g, t_len), "",
                      {"demos": [int(i) for i in np.asarray(index)]}, act=c_rollout.replay_act)
    raise ValueError(f"unknown method kind {m.kind!r}")
