"""IPK-MBPO, the paper's method (docs/method.md §6): MBPO guided by the basic controller.

- Initial exploration: the robot runs the basic controller (a_bas); a uniform action a_uni is
  drawn too and its outcome estimated by local linearity, so each step stores the 7-tuple
  (o, a_mbpo, r_mbpo, o'_mbpo, a_real, r_real, o'_real).
- At the end of exploration the basic controller's accuracy (μ̂, Σ̂) is estimated from that data,
  making G_bas = N(a_bas(1+μ̂), a_bas²Σ̂).
- Then the robot runs the fusion controller: G_gau (the actor's pre-tanh Gaussian) and G_bas fused
  by the weighted Kalman rule with ζ_bas, sampled, squashed. The MBPO half of the tuple is the
  actor's own sample a_gau, its shaped reward r_gau and the model's prediction of o'_gau.
- ζ_bas follows the KL(G_bas‖G_gau) of the visited states (dual, tanh or fixed rule); SAC batches
  mix the MBPO and real halves by ζ, and env and model data by MBPO's real ratio.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ipk_jax import replay
from ipk_jax.agents import ensemble
from ipk_jax.agents.base import Knobs, Transition
from ipk_jax.agents.ipk import equations as ipk_lib
from ipk_jax.agents.mbpo.agent import MBPOConfig, ModelBranch, crossed, model_metrics_template, reached
from ipk_jax.agents.sac import equations as sac_lib
from ipk_jax.agents.sac.agent import SACAlgo, SACAlgoConfig, require_resolved
from ipk_jax.agents.slices import Slices, mask_like, on_slice
from ipk_jax.priors import accuracy
from ipk_jax.priors.basic import basic_action, basic_action_with, motor_choices

KL_MODES = ("update", "stored")
ROLLOUT_POLICIES = ("fused", "actor")


@dataclasses.dataclass(frozen=True)
class IPKConfig:
    """The prior-guided parts of IPK-MBPO (docs/method.md §6.1-6.2, §6.5-6.8)."""

    zeta: ipk_lib.ZetaConfig = ipk_lib.ZetaConfig()
    var_floor: float = 1e-2
    """Floor of G_bas's variance (it is a_bas² Σ̂, zero where a_bas = 0)."""
    eps: float = 1e-3
    """Guard for small basic actions and image displacements in augmentation and estimation."""
    accuracy_min_action: float = 0.5
    """A motor's step counts in the accuracy estimate (μ̂, Σ̂ per unit action) only where its basic
    action is at least this large. The estimate divides the image deviation by the action; the basic
    controller's small commands (2|w|/(|w|+|l|) on the minor axis) do not cause the image motion seen
    along their axis, and dividing by them made Σ̂ 3-1500 on the simulator (G_bas then a random
    walk); from 0.3 up Σ̂ is 0.3-0.6 and G_bas tracks as well as the basic controller."""
    action_scale: float | None = None
    """Set-point change per unit action, for the augmented accumulated actions; None: the env's
    env.action_scale (set by `ipk_jax.agents.registry.resolve`; a different value is refused there)."""
    motor_travel: float | None = None
    """Set-point limit, for the augmented accumulated actions; None: the env's env.motor_travel
    (set by `ipk_jax.agents.registry.resolve`)."""

    kl_mode: str = "update"
    """update (docs/method.md §6.7): KL(G_bas‖G_gau) computed at update time on the batch's states with the
    current actor; the critic learns r − ζ_bas (KL + D0) on every row and the actor's loss gains
    ζ_bas·KL. stored (ablation, the earlier behaviour): the MBPO half's reward r_gau is computed
    once at acting time with the acting actor and stored; the actor gets no KL gradient."""
    rollout_policy: str = "fused"
    """Controller of the model rollouts: fused (the one the robot executes, docs/method.md §6.3) or actor."""

    def __post_init__(self):
        if self.kl_mode not in KL_MODES:
            raise ValueError(f"ipk.kl_mode must be one of {list(KL_MODES)}, got {self.kl_mode!r}")
        if self.rollout_policy not in ROLLOUT_POLICIES:
            raise ValueError(f"ipk.rollout_policy must be one of {list(ROLLOUT_POLICIES)}, got {self.rollout_policy!r}")
        if self.var_floor <= 0:
            raise ValueError(f"ipk.var_floor must be > 0, got {self.var_floor}")
        if self.eps <= 0:
            raise ValueError(f"ipk.eps must be > 0, got {self.eps}")
        if not 0 < self.accuracy_min_action < 1:
            raise ValueError(f"ipk.accuracy_min_action must be in (0, 1), got {self.accuracy_min_action}")


def example_ipk_transition(obs_size: int, action_size: int) -> dict:
    """One row of D_env: the 7-tuple plus the episode-end flag."""
    o, a, r = jnp.zeros(obs_size), jnp.zeros(action_size), jnp.zeros(())
    return {
        "obs": o,
        "a_mbpo": a,
        "r_mbpo": r,
        "next_mbpo": o,
        "a_real": a,
        "r_real": r,
        "next_real": o,
        "done": r,
        "moved_on": r,
    }


@struct.dataclass
class IPKState:
    sac: sac_lib.SACState
    env_buffer: replay.ReplayBuffer  # 7-tuples
    model_buffer: replay.ReplayBuffer  # model rollouts (o, a, r, o', done)
    model: ensemble.EnsembleState
    model_metrics: dict
    zeta: ipk_lib.ZetaState
    zeta_params: ipk_lib.ZetaParams  # traced, so sweeps vmap over D0 and ζ
    variant: "VariantKnobs"  # traced: which algorithm of the comparison this run is
    table: jax.Array  # (4, 2) the prior: motor image directions
    mu_hat: jax.Array  # (4,) basic controller accuracy, set at the end of exploration
    sigma2_hat: jax.Array  # (4,)


def real_part(rows: dict) -> Transition:
    """The real half (o, a_real, r_real, o'_real) of 7-tuples."""
    return Transition(rows["obs"], rows["a_real"], rows["r_real"], rows["next_real"], rows["done"])


def mbpo_part(rows: dict) -> Transition:
    """The MBPO half (o, a_mbpo, r_mbpo, o'_mbpo) of 7-tuples."""
    return Transition(rows["obs"], rows["a_mbpo"], rows["r_mbpo"], rows["next_mbpo"], rows["done"])


def select_rows(mask, a: Transition, b: Transition) -> Transition:
    """Row-wise choice between two batches of the same structure."""

    def pick(x, y):
        return jnp.where(mask.reshape(mask.shape + (1,) * (x.ndim - 1)), x, y)

    return jax.tree.map(pick, a, b)


SOURCE_REAL, SOURCE_MBPO, SOURCE_MODEL = 0, 1, 2


def compose_batch(env_rows: dict, model_rows: Transition, real_ratio, mbpo_share) -> tuple[Transition, jax.Array]:
    """One SAC batch (docs/method.md §6.8): its leading round(real_ratio·B) rows are env rows, of which the
    leading round(mbpo_share·n_env) are MBPO halves (o, a_mbpo, r_mbpo, o'_mbpo) and the rest real
    halves (o, a_real, r_real, o'_real); the remaining rows are model rows. `env_rows` (7-tuples)
    and `model_rows` are B rows each; both shares may be traced. Returns the batch and each row's
    source (SOURCE_*)."""
    batch_size = model_rows.reward.shape[0]
    row = jnp.arange(batch_size)
    n_env = jnp.round(jnp.clip(real_ratio, 0.0, 1.0) * batch_size).astype(jnp.int32)
    n_mbpo = jnp.round(jnp.clip(mbpo_share, 0.0, 1.0) * n_env).astype(jnp.int32)
    env_batch = select_rows(row < n_mbpo, mbpo_part(env_rows), real_part(env_rows))
    batch = select_rows(row < n_env, env_batch, model_rows)
    source = jnp.where(row < n_mbpo, SOURCE_MBPO, jnp.where(row < n_env, SOURCE_REAL, SOURCE_MODEL))
    return batch, source


VARIANTS = ("ipk", "mbpo", "sac", "basic")


@struct.dataclass
class VariantKnobs:
    """Which algorithm of the comparison a run of this one learner is, held as state so that one
    compiled program runs them all (`ipk_jax.family`; docs/method.md §6.10):
    - ipk (IPK-MBPO): `guided`; the basic controller explores, ζ_bas weighs the prior, the MBPO
      halves join the batches and the KL the updates;
    - mbpo: not guided (uniform exploration, ζ_bas ≡ 0 so the executed action is the actor's own
      sample, no MBPO halves, no KL), model rows at its real ratio;
    - sac: mbpo with real ratio 1 (no model rows);
    - basic: the basic controller acts throughout and nothing learns (G = 0)."""

    guided: jax.Array  # bool
    basic_only: jax.Array  # bool
    real_ratio: jax.Array  # float32: env rows' share of each SAC batch (1: no model rows)
    rollout_length: jax.Array  # int32: k, model steps kept of each rollout (<= the program's)
    model_capacity: jax.Array  # int32: rows the model buffer keeps (<= the program's)
    rollout_actor: jax.Array  # bool: the model rollouts follow the actor alone (ipk.rollout_policy actor)


@dataclasses.dataclass(frozen=True)
class Parts:
    """The parts a compiled learner holds (static): a program holds a part if any member uses it,
    and a member that does not use a part is unaffected by it, so its results equal those of its
    own run, which holds only its own parts."""

    learner: bool = True  # SAC updates (every variant but basic)
    model: bool = True  # ensemble training and model rollouts (real ratio < 1: ipk, mbpo)
    prior: bool = True  # the prior's own evaluations, the actor alone and the prior (ipk)

    @classmethod
    def of(cls, variant: str) -> "Parts":
        return cls(learner=variant != "basic", model=variant in ("ipk", "mbpo"), prior=variant == "ipk")

    def union(self, other: "Parts") -> "Parts":
        return Parts(*(a or b for a, b in zip(dataclasses.astuple(self), dataclasses.astuple(other))))


@dataclasses.dataclass(frozen=True)
class IPKAlgo:
    sac_config: sac_lib.SACConfig
    sac_algo: SACAlgoConfig
    ens_config: ensemble.EnsembleConfig
    mbpo: MBPOConfig
    config: IPKConfig
    table: tuple  # the calibrated 4x2 prior, as nested tuples (static, hashable)
    obs_size: int
    action_size: int
    masked_updates: bool = False  # see SACAlgo.masked_updates
    variant: str = "ipk"
    """The algorithm this learner's own settings (`knobs`) make it: one of VARIANTS."""
    parts: Parts | None = None
    """The parts compiled in; None: the variant's own (`Parts.of`)."""
    slices: Slices | None = None
    """In a family program, which members run each part (`ipk_jax.agents.slices`); None: every
    member of a vmap runs every part compiled in (a run of its own, a sweep of one kind)."""

    def __post_init__(self):
        require_resolved(sac=self.sac_config, sac_algo=self.sac_algo, mbpo=self.mbpo, ipk=self.config)
        if self.variant not in VARIANTS:
            raise ValueError(f"variant must be one of {list(VARIANTS)}, got {self.variant!r}")
        if self.parts is None:
            object.__setattr__(self, "parts", Parts.of(self.variant))

    @functools.cached_property  # built once: a frozen dataclass keeps it in its __dict__
    def base(self) -> SACAlgo:
        return SACAlgo(self.sac_config, self.sac_algo, self.obs_size, self.action_size, self.masked_updates)

    @functools.cached_property
    def branch(self) -> ModelBranch:
        return ModelBranch(self.ens_config, self.mbpo)

    @property
    def exploration_steps(self) -> int:
        """Env steps the basic controller runs first (left out of the comparison's returns)."""
        return self.sac_algo.initial_exploration

    def knobs(self) -> Knobs:
        """This run's own settings held as state: SAC's (`SACAlgo.knobs`; G = 0 for basic), the ζ
        rule's (held at ζ_bas = 0 with no KL unless guided) and the variant's (`VariantKnobs`)."""
        own = Parts.of(self.variant)  # which parts the variant uses, in one place
        guided, models = own.prior, own.model
        zeta = ipk_lib.ZetaParams.from_config(self.config.zeta, self.config.kl_mode)
        if not guided:
            zeta = zeta.replace(
                fixed_rule=jnp.asarray(True), zeta_fixed=jnp.float32(0.0), kl_at_update=jnp.asarray(False)
            )
        knobs = self.base.knobs().replace(zeta=zeta)
        if not own.learner:
            knobs = knobs.replace(sac=knobs.sac.replace(updates_per_step=jnp.int32(0)))
        return knobs.replace(
            variant=VariantKnobs(
                guided=jnp.asarray(guided),
                basic_only=jnp.asarray(self.variant == "basic"),
                real_ratio=jnp.float32(self.mbpo.real_ratio if models else 1.0),
                rollout_length=jnp.int32(self.mbpo.rollout_length if models else 0),
                model_capacity=jnp.int32(self.mbpo.model_capacity if models else 1),
                rollout_actor=jnp.asarray(self.config.rollout_policy == "actor"),
            )
        )

    def init(self, key: jax.Array, knobs: Knobs | None = None) -> IPKState:
        """A fresh state; `knobs` (a sweep's or a family's) replace this run's own settings where given."""
        sac_key, model_key = jax.random.split(key)
        own = self.knobs()
        params = own.zeta if knobs is None or knobs.zeta is None else knobs.zeta
        variant = own.variant if knobs is None or knobs.variant is None else knobs.variant
        if knobs is None or knobs.sac is None:
            knobs = Knobs(sac=own.sac)
        return IPKState(
            sac=self.base.init_sac(sac_key, knobs),
            env_buffer=replay.init(
                example_ipk_transition(self.obs_size, self.action_size), self.sac_algo.replay_capacity
            ),
            model_buffer=replay.init(
                Transition.example(self.obs_size, self.action_size), self.mbpo.model_capacity if self.parts.model else 1
            ),
            model=ensemble.init(self.ens_config, model_key, self.obs_size, self.action_size),
            model_metrics=model_metrics_template(self.ens_config),
            zeta=ipk_lib.zeta_init(self.config.zeta, params),
            zeta_params=params,
            variant=variant,
            table=jnp.asarray(np.asarray(self.table, np.float32)),
            mu_hat=jnp.zeros(self.action_size),
            sigma2_hat=jnp.zeros(self.action_size),
        )

    # ------------------------------------------------------------------------------- acting
    def _basic_actions(self, state: IPKState, obs, key):
        """The basic controller's action for each row, its motor choices drawn from `key`."""
        return jax.vmap(basic_action, in_axes=(None, 0, 0))(state.table, obs, jax.random.split(key, obs.shape[0]))

    def _basic_gaussian(self, state: IPKState, a_bas):
        return accuracy.basic_gaussian(a_bas, state.mu_hat, state.sigma2_hat, self.config.var_floor)

    def prior_kl(self, state: IPKState, obs, mu_gau, var_gau):
        """KL(G_bas(s) ‖ G_gau(s)) per row, G_bas in expectation over the basic controller's random
        motor choice: Σ_c p_c KL(G_bas^c ‖ G_gau) over every choice c of one motor per image axis."""
        choices, probability = motor_choices(self.table)
        kl = jnp.zeros(obs.shape[:-1])
        with jax.named_scope("prior_kl"):
            for motors, p in zip(choices, probability):
                a_bas = jax.vmap(lambda o: basic_action_with(state.table, o, motors))(obs)
                mu_bas, var_bas = self._basic_gaussian(state, a_bas)
                kl = kl + p * ipk_lib.prior_kl(mu_bas, var_bas, mu_gau, var_gau, state.table)
        return kl

    def fused_policy(self, state: IPKState, obs, key):
        """The fusion controller's sampled action (docs/method.md §6.5) for a batch of observations."""
        bas_key, fus_key = jax.random.split(key)
        a_bas = self._basic_actions(state, obs, bas_key)
        mu_gau, std_gau = sac_lib.actor_gaussian(self.base.sac, state.sac.actor_params, obs)
        mu_bas, var_bas = self._basic_gaussian(state, a_bas)
        return ipk_lib.fused_action(mu_gau, std_gau, mu_bas, var_bas, state.zeta.zeta, fus_key)[0]

    def _controllers(self, state: IPKState, obs, key):
        """Everything both controllers say about a batch of observations."""
        bas_key, uni_key, gau_key, fus_key = jax.random.split(key, 4)
        a_bas = self._basic_actions(state, obs, bas_key)
        mu_gau, std_gau = sac_lib.actor_gaussian(self.base.sac, state.sac.actor_params, obs)
        mu_bas, var_bas = self._basic_gaussian(state, a_bas)
        a_fus, _ = ipk_lib.fused_action(mu_gau, std_gau, mu_bas, var_bas, state.zeta.zeta, fus_key)
        a_gau = jnp.tanh(mu_gau + std_gau * jax.random.normal(gau_key, mu_gau.shape))
        a_uni = jax.random.uniform(uni_key, a_bas.shape, minval=-1.0, maxval=1.0)
        kl = self.prior_kl(state, obs, mu_gau, std_gau**2)
        return a_bas, a_uni, a_fus, a_gau, kl

    def act(self, state: IPKState, obs, key, env_steps):
        a_bas, a_uni, a_fus, a_gau, kl = self._controllers(state, obs, key)
        exploring = env_steps < self.sac_algo.initial_exploration
        v = state.variant
        # IPK-MBPO explores with the basic controller, MBPO and SAC with uniform actions
        action = jnp.where(exploring, jnp.where(v.guided, a_bas, a_uni), a_fus)
        action = jnp.where(v.basic_only, a_bas, action)
        extras = {"a_bas": a_bas, "a_mbpo": jnp.where(exploring, a_uni, a_gau), "kl": kl}
        return action, extras

    def eval_act(self, state: IPKState, obs, key):
        """The fusion controller's deterministic action: tanh of the fused mean (the basic
        controller's motor choice drawn from `key`)."""
        a_bas = self._basic_actions(state, obs, key)
        mu_gau, std_gau = sac_lib.actor_gaussian(self.base.sac, state.sac.actor_params, obs)
        mu_bas, var_bas = self._basic_gaussian(state, a_bas)
        mu_fus, _ = ipk_lib.weighted_kalman_fusion(mu_gau, std_gau**2, mu_bas, var_bas, state.zeta.zeta)
        return jnp.where(state.variant.basic_only, a_bas, jnp.tanh(mu_fus))

    def eval_actor(self, state: IPKState, obs, key):
        """The learned actor alone, tanh(μ_gau): whether learning overtook the prior (docs/method.md §6.9)."""
        return self.base.eval_act(state, obs, key)

    def eval_prior(self, state: IPKState, obs, key):
        """The prior as the fusion executes it at ζ_bas = 1: tanh(a_bas (1 + μ̂)), μ̂ estimated
        from this run's exploration (μ̂ = 0 before its end: tanh(a_bas), not the basic
        controller's a_bas)."""
        a_bas = self._basic_actions(state, obs, key)
        return jnp.tanh(self._basic_gaussian(state, a_bas)[0])

    @property
    def eval_policies(self) -> dict:
        """Deterministic policies the trainer evaluates each epoch, by metric prefix: the executed
        one, and where the prior is a part, the actor alone and the prior."""
        if not self.parts.prior:
            return {"": self.eval_act}
        return {"": self.eval_act, "actor_": self.eval_actor, "prior_": self.eval_prior}

    def q_value(self, state: IPKState, obs, action):
        """min_i Q_i(s, a); NaN for a run that learns nothing (basic)."""
        q = self.base.q_value(state, obs, action)
        return jnp.where(state.sac.knobs.updates_per_step > 0, q, jnp.nan)

    # ------------------------------------------------------------------------------ learning
    def _tuples(self, state: IPKState, transition: Transition, key, exploring):
        """The 7-tuples of a batch of env steps (docs/method.md §6.1, §6.7)."""
        obs, a_real, r_real, next_real = transition.obs, transition.action, transition.reward, transition.next_obs
        extras = transition.extras
        next_uni, r_uni = accuracy.local_linear_augmentation(
            obs,
            next_real,
            extras["a_bas"],
            extras["a_mbpo"],
            r_real,
            state.table,
            self.config.eps,
            action_scale=self.config.action_scale,
            travel=self.config.motor_travel,
            d0=state.zeta_params.d0,
        )
        next_gau, _, _ = ensemble.predict(self.ens_config, state.model, obs, extras["a_mbpo"], key)
        # kl_mode "update": the KL is applied at update time, on every row (`sac_inputs`); "stored"
        # (ablation): the acting-time KL, frozen into the reward. A traced switch (ZetaParams).
        stored = ipk_lib.shaped_reward(r_real, extras["kl"], state.zeta.zeta, state.zeta_params.d0)
        r_gau = jnp.where(state.zeta_params.kl_at_update, r_real, stored)
        return {
            "obs": obs,
            "a_mbpo": extras["a_mbpo"],
            "r_mbpo": jnp.where(exploring, r_uni, r_gau),
            "next_mbpo": jnp.where(exploring, next_uni, next_gau),
            "a_real": a_real,
            "r_real": r_real,
            "next_real": next_real,
            "done": transition.done,
            # only the simulator knows where the target jumped on; elsewhere no step is left out for it
            "moved_on": jnp.zeros_like(r_real) if transition.moved_on is None else transition.moved_on,
        }

    def sample_batch(self, env_buffer, model_buffer, key, mbpo_share, real_ratio=None):
        """One SAC batch from D_env's 7-tuples and D_model (see `compose_batch`), with its rows'
        sources; `real_ratio`: the run's (`VariantKnobs`), None for the config's."""
        env_key, model_key = jax.random.split(key)
        batch = self.sac_config.batch_size
        return compose_batch(
            replay.sample(env_buffer, env_key, batch),
            replay.sample(model_buffer, model_key, batch),
            self.mbpo.real_ratio if real_ratio is None else real_ratio,
            mbpo_share,
        )

    def _estimate_accuracy(self, buffer: replay.ReplayBuffer, table):
        """μ̂, Σ̂ of the basic controller from the exploration rows (docs/method.md §6.2). Steps where the
        target jumped to its next waypoint or the episode ended are left out."""
        d = buffer.data
        rows = jnp.arange(buffer.capacity)
        valid = (rows < buffer.size) & (d["done"] < 0.5) & (d["moved_on"] < 0.5)
        return accuracy.estimate_accuracy(
            d["obs"][:, :2],
            d["next_real"][:, :2],
            d["a_real"],
            valid,
            self.config.eps,
            table=table,
            min_action=self.config.accuracy_min_action,
        )

    def observe(self, state: IPKState, transition: Transition, key, env_steps):
        tuple_key, model_key, learn_key = jax.random.split(key, 3)
        n = transition.reward.shape[0]
        explore_steps = self.sac_algo.initial_exploration
        exploring = (env_steps - n) < explore_steps  # these steps were taken by the basic controller
        with jax.named_scope("tuples"):
            env_buffer = replay.insert(state.env_buffer, self._tuples(state, transition, tuple_key, exploring))

        # End of exploration: estimate the basic controller's accuracy, once.
        ends_exploration = reached(env_steps, n, explore_steps)
        mu_hat, sigma2_hat = jax.lax.cond(
            ends_exploration,
            lambda: self._estimate_accuracy(env_buffer, state.table),
            lambda: (state.mu_hat, state.sigma2_hat),
        )

        # ζ follows the KL of the states the fusion controller visits.
        kl_mean = jnp.mean(transition.extras["kl"])
        zeta, _ = ipk_lib.zeta_update(self.config.zeta, state.zeta, kl_mean, state.zeta_params)
        zeta = jax.tree.map(lambda new, old: jnp.where(exploring, old, new), zeta, state.zeta)

        # Model on the real halves; rollouts of the executed (fused) controller from env-buffer states.
        train_model = (env_steps >= explore_steps) & (
            crossed(env_steps, n, self.mbpo.model_train_freq) | ends_exploration
        )
        v = state.variant

        rollout_state = state.replace(zeta=zeta, mu_hat=mu_hat, sigma2_hat=sigma2_hat)

        def fit(args):
            model, model_buffer, metrics = args
            return self.branch.train_and_rollout(
                model,
                model_buffer,
                real_part(env_buffer.data),
                env_buffer.size,
                lambda k, b: replay.sample(env_buffer, k, b)["obs"],
                self.rollout_policy(rollout_state),
                model_key,
                env_steps,
                metrics,
                rollout_length=v.rollout_length,
                capacity=v.model_capacity,
            )

        def fit_slices(args):  # the same, run only by the members of the model's slices
            model, model_buffer, metrics = args
            branch, s = self.branch, self.slices
            (trained, fit, errors), inside = on_slice(
                s.model,
                lambda *a: branch.fit_many(*a, s.together),
                model,
                real_part(env_buffer.data),
                env_buffer.size,
                model_key,
            )
            model = mask_like(inside, trained, model)
            start_obs = replay.sample(env_buffer, branch.keys(model_key)["start"], self.mbpo.rollout_batch)["obs"]
            policy_state = rollout_state.replace(env_buffer=None, model_buffer=None, model=None, model_metrics=None)
            buffer, rolled = model_buffer, None
            for lo, hi, k in s.rollouts:

                def roll(model, buffer, obs, policy_state, key, length, capacity, k=k):
                    policy = self.rollout_policy(policy_state)
                    return branch.roll(model, buffer, obs, policy, key, env_steps, length, capacity, steps=k)

                (new_buffer, new_rolled), here = on_slice(
                    (lo, hi),
                    jax.vmap(roll),
                    model,
                    model_buffer,
                    start_obs,
                    policy_state,
                    model_key,
                    v.rollout_length,
                    v.model_capacity,
                )
                buffer = mask_like(here, new_buffer, buffer)
                rolled = new_rolled if rolled is None else mask_like(here, new_rolled, rolled)
            return model, buffer, mask_like(inside, branch.figures(fit, errors, rolled, metrics), metrics)

        model_parts = (state.model, state.model_buffer, state.model_metrics)
        if self.parts.model:
            with jax.named_scope("model"):
                fit_fn = fit if self.slices is None else fit_slices
                model_parts = jax.lax.cond(train_model, fit_fn, lambda args: args, model_parts)
        model, model_buffer, model_metrics = model_parts

        new = state.replace(
            env_buffer=env_buffer,
            model_buffer=model_buffer,
            model=model,
            model_metrics=model_metrics,
            zeta=zeta,
            mu_hat=mu_hat,
            sigma2_hat=sigma2_hat,
        )
        sample, penalty, share = self.sac_inputs(new)
        has_rows = (model_buffer.size > 0) | (v.real_ratio >= 1.0)  # SAC's batches need no model rows
        ready = (
            has_rows
            & (env_buffer.size >= self.sac_config.batch_size)
            & (env_steps >= self.sac_algo.learning_starts)
            & (state.sac.knobs.updates_per_step > 0)
        )
        with jax.named_scope("sac"):
            if self.slices is None or not self.parts.learner:
                sac_state, metrics = self.base.learn(state.sac, sample, learn_key, ready, penalty, self.parts.learner)
            else:
                sac_state, metrics = self.base.learn_in_rounds(
                    state.sac, sample, learn_key, ready, self.policy_penalty, self.penalty_data(new), self.slices.rounds
                )
        nan = jnp.float32(jnp.nan)
        guided = lambda x: jnp.where(v.guided, x, nan)  # the prior's figures; none for MBPO, SAC, basic
        metrics = dict(metrics, kl=guided(kl_mean), zeta_bas=guided(zeta.zeta), mbpo_share=guided(share))
        return new.replace(sac=sac_state), metrics

    def sac_inputs(self, state: IPKState):
        """(sample_fn, penalty, MBPO share) of the SAC updates at `state`: ζ-weighted env batches
        mixed with model rows, and the update-time KL to the prior in policy improvement (weight 0
        with kl_mode "stored", whose KL is in the stored reward)."""
        share = ipk_lib.mbpo_share(
            state.zeta.zeta, self.config.zeta.sampling_rule, self.config.zeta.share_min, self.config.zeta.share_max
        )
        share = jnp.where(state.variant.guided, share, 0.0)  # MBPO and SAC learn from real halves only
        sample = lambda k: self.sample_batch(state.env_buffer, state.model_buffer, k, share, state.variant.real_ratio)[
            0
        ]
        return sample, self.policy_penalty(self.penalty_data(state)), share

    def penalty_data(self, state: IPKState):
        """What the update-time KL penalty of `state` reads: the prior (its table, μ̂, Σ̂), the
        penalty's weight and D0."""
        prior = IPKState(
            sac=None,
            env_buffer=None,
            model_buffer=None,
            model=None,
            model_metrics=None,
            zeta=None,
            zeta_params=None,
            variant=None,
            table=state.table,
            mu_hat=state.mu_hat,
            sigma2_hat=state.sigma2_hat,
        )
        weight = jnp.where(state.zeta_params.kl_at_update, state.zeta.zeta, 0.0)
        return prior, weight, state.zeta_params.d0

    def policy_penalty(self, data) -> sac_lib.PolicyPenalty:
        """The KL penalty of `penalty_data`."""
        prior, weight, d0 = data

        def kl_of(actor_params, obs):
            mu_gau, std_gau = sac_lib.actor_gaussian(self.base.sac, actor_params, obs)
            return self.prior_kl(prior, obs, mu_gau, std_gau**2)

        return sac_lib.PolicyPenalty(kl_of, weight, d0)

    def rollout_policy(self, state: IPKState):
        """The model rollouts' controller at `state`: the fused one, or the actor alone where the run's
        `VariantKnobs.rollout_actor` says (data, so both are computed)."""

        def policy(obs, k):
            fused = self.fused_policy(state, obs, k)
            actor = sac_lib.sample_action(self.base.sac, state.sac.actor_params, obs, k)[0]
            return jnp.where(state.variant.rollout_actor, actor, fused)

        return policy

    def summary(self, state: IPKState) -> dict:
        """Per-epoch figures that are state; a run's figures of parts it does not use are those of
        its own run, which lacks them (the model's for SAC and basic, the prior's unless guided)."""
        v, nan = state.variant, jnp.float32(jnp.nan)
        uses_model = v.real_ratio < 1.0
        model = jax.tree.map(
            lambda x, unused: jnp.where(uses_model, x, unused),
            state.model_metrics,
            model_metrics_template(self.ens_config),
        )
        guided = lambda x: jnp.where(v.guided, x, nan)
        return dict(
            model,
            model_buffer_size=jnp.where(uses_model, state.model_buffer.size, 0),
            zeta_bas_end=guided(state.zeta.zeta),
            mu_hat=guided(state.mu_hat),
            sigma2_hat=guided(state.sigma2_hat),
        )
