"""The learning step of the agent (paper Algorithm 1, inner loop): TDM, then QT, then EMA target.

A step whose losses or gradients are not finite is skipped (parameters and optimiser states
unchanged) and counted, so one bad batch cannot poison a run.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from qttdm_jax import normalizer, qt, replay, tdm
from qttdm_jax.config import ExperimentConfig


@struct.dataclass
class Learner:
    """Everything an update changes. `params` (`{"tdm": ..., "qt": ...}`, the models the agent
    trains: "tdm" and "qt" hold one each) and `opt_state` (the same keys) are trained; `obs_stats`
    (`agent.obs_norm`'s statistics) are not: `observe` merges each new episode into them."""

    params: dict[str, Any]
    opt_state: dict[str, Any]
    target_qt: Any  # None for the "tdm" agent
    obs_stats: normalizer.ObsStats
    updates: jax.Array  # [] int32, updates applied or skipped so far
    skipped: jax.Array  # [] int32, consecutive non-finite updates
    skipped_total: jax.Array  # [] int32

    @property
    def acting_params(self) -> dict[str, Any]:
        """What the planner's `Models` see: `{"tdm", "qt", "obs_norm"}`, less the model the
        agent does not train."""
        return dict(self.params, obs_norm=self.obs_stats)


class LearnerFns(NamedTuple):
    init: Callable[[jax.Array], Learner]
    update: Callable[[Learner, replay.Buffer, jax.Array], tuple[Learner, dict[str, jax.Array]]]


def _adam(lr, c) -> optax.GradientTransformation:
    """Paper Table 4's optimiser from a `tdm` or `qt` config section (`lr` may be a schedule)."""
    return optax.chain(
        optax.clip_by_global_norm(c.grad_clip),
        optax.add_decayed_weights(c.weight_decay),
        optax.scale_by_adam(b1=c.adam_b1, b2=c.adam_b2, eps=c.adam_eps),
        optax.scale_by_learning_rate(lr),
    )


def gradient_step(loss_fn, optimizer: optax.GradientTransformation):
    """`step(params, opt_state, *args) -> (loss, aux, grads, params, opt_state)`: one optimiser
    step on `loss_fn(params, *args) -> (loss, aux)` (as brax's `training/gradients.py`)."""
    grad_fn = jax.value_and_grad(loss_fn, has_aux=True)

    def step(params, opt_state, *args):
        (loss, aux), grads = grad_fn(params, *args)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return loss, aux, grads, optax.apply_updates(params, updates), opt_state

    return step


def observe(learner: Learner, obs: jax.Array) -> Learner:
    """Merge newly collected observations `[..., M]` into the running statistics."""
    return learner.replace(obs_stats=normalizer.update(learner.obs_stats, obs))


def model_inputs(config: ExperimentConfig, stats, batch: dict, keys: tuple[str, ...]) -> dict:
    """`batch` with the observation entries `keys` normalised when `agent.obs_norm` is on."""
    if not config.agent.obs_norm:
        return batch
    return dict(batch, **{k: normalizer.normalize(stats, batch[k]) for k in keys})


def _all_finite(*trees) -> jax.Array:
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(trees)]))


def make_learner(config: ExperimentConfig, tdm_spec, qt_spec, total_updates: int) -> LearnerFns:
    """The learner of a run with `total_updates` updates: `init(key) -> Learner` and
    `update(learner, buffer, key) -> (learner, metrics)`, pure and jit/vmap-safe: a TDM step
    (eq. 8) and a QT step (eq. 9) for the models the agent trains, the EMA target moved every
    `qt.target_update_every` updates. `metrics`: scalars named in `METRIC_NAMES`, those of a
    model the agent does not train left out.
    """
    t, q, agent, sampling = config.tdm, config.qt, config.agent, config.train.replay_sampling
    qt_lr = optax.linear_schedule(q.lr, 0.0, max(int(total_updates), 1)) if q.lr_decay else q.lr
    optimizers = {"tdm": _adam(t.lr, t), "qt": _adam(qt_lr, q)}
    steps = {"tdm": gradient_step(lambda p, *a: tdm.loss(tdm_spec, p, *a), optimizers["tdm"]),
             "qt": gradient_step(lambda p, *a: qt.loss(qt_spec, p, *a), optimizers["qt"])}

    def init(key: jax.Array) -> Learner:
        k_tdm, k_qt = jax.random.split(key)
        params = {}
        if agent.uses_tdm:
            params["tdm"] = tdm.init(tdm_spec, k_tdm)
        if agent.uses_qt:
            params["qt"] = qt.init(qt_spec, k_qt)
        zero = jnp.zeros((), jnp.int32)
        return Learner(params=params,
                       opt_state={k: optimizers[k].init(v) for k, v in params.items()},
                       target_qt=jax.tree.map(jnp.copy, params["qt"]) if agent.uses_qt else None,
                       obs_stats=normalizer.init(tdm_spec.obs_size),
                       updates=zero, skipped=zero, skipped_total=zero)

    def update(learner: Learner, buffer: replay.Buffer, key: jax.Array):
        k_seg, k_tdm, k_nstep, k_qt = jax.random.split(key, 4)
        args = {}
        with jax.named_scope("replay"):
            if agent.uses_tdm:
                seg = replay.sample_segments(buffer, k_seg, t.batch_size, t.context_steps,
                                             sampling)
                args["tdm"] = (model_inputs(config, learner.obs_stats, seg, ("obs",)), k_tdm)
            if agent.uses_qt:
                batch = replay.sample_nstep(buffer, k_nstep, q.batch_size, q.n_step,
                                            agent.discount, sampling)
                batch = model_inputs(config, learner.obs_stats, batch, ("obs", "next_obs"))
                args["qt"] = (learner.target_qt, batch, k_qt)
        params, opt_state = dict(learner.params), dict(learner.opt_state)
        finite, metrics = jnp.ones((), jnp.bool_), {}
        for name, a in args.items():
            with jax.named_scope(f"{name}_step"):
                loss, aux, grads, params[name], opt_state[name] = steps[name](
                    params[name], opt_state[name], *a)
            finite &= _all_finite(loss, grads)
            metrics.update({f"{name}_loss": loss,
                            f"{name}_grad_norm": optax.tree_utils.tree_norm(grads)})
            if name == "tdm":
                metrics.update(state_loss=aux["state_mse"], reward_loss=aux["reward_nll"])

        def select(cond, new, old):
            return jax.tree.map(lambda n, o: jnp.where(cond, n, o), new, old)

        params = select(finite, params, learner.params)
        updates = learner.updates + 1
        target = learner.target_qt
        if agent.uses_qt:
            do_ema = finite & (updates % q.target_update_every == 0)
            target = select(do_ema, qt.ema(target, params["qt"], q.ema_tau), target)
        skipped = (~finite).astype(jnp.int32)
        learner = learner.replace(
            params=params,
            opt_state=select(finite, opt_state, learner.opt_state),
            target_qt=target,
            updates=updates,
            skipped=jnp.where(finite, 0, learner.skipped + 1),
            skipped_total=learner.skipped_total + skipped,
        )
        metrics["skipped"] = skipped.astype(jnp.float32)
        return learner, metrics

    return LearnerFns(init, update)


# The metrics of an update, each with its column in the run's logs (metrics.csv, TensorBoard).
# A training iteration reports the mean over its updates, or for a count the sum (an integer
# column); a model the agent does not train reports NaN.
METRIC_NAMES = ("tdm_loss", "state_loss", "reward_loss", "qt_loss", "tdm_grad_norm",
                "qt_grad_norm", "skipped")
METRIC_COLUMNS = {k: k for k in METRIC_NAMES} | {"skipped": "skipped_updates"}
MODEL_OF = {k: "qt" if k.startswith("qt_") else "tdm" for k in METRIC_NAMES if k != "skipped"}
COUNTS = ("skipped",)


def iteration_metrics(metrics: dict[str, jax.Array] | None) -> dict[str, jax.Array]:
    """One iteration's metrics from those of its updates (stacked [U]; None: it made none)."""
    def one(k):
        v = (metrics or {}).get(k)
        if v is None:
            return jnp.full((), 0.0 if k in COUNTS else jnp.nan, jnp.float32)
        return jnp.sum(v) if k in COUNTS else jnp.mean(v)

    return {k: one(k) for k in METRIC_NAMES}
