"""One learning step of the agent (paper Algorithm 1, inner loop): TDM, then QT, then EMA target.

The optimisers follow paper Table 4: Adam(0.9, 0.99, eps 1e-5) with L2 weight decay added to the
gradient (torch's Adam semantics), global-norm clipping, and for MetaWorld a QT learning rate that
decays linearly to 0 over the run. A step whose losses or gradients are not finite is skipped
(parameters and optimiser states unchanged) and counted, so one bad batch cannot poison a run.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from qttdm_jax import normalizer, qt, replay, tdm
from qttdm_jax.config import ExperimentConfig


@struct.dataclass
class Learner:
    """Everything an update changes. `params = {"tdm": ..., "qt": ..., "obs_norm": ObsStats}`;
    the statistics are not trained: `observe` merges each new episode into them."""

    params: dict[str, Any]
    target_qt: Any
    opt_tdm: Any
    opt_qt: Any
    updates: jax.Array  # [] int32, updates applied or skipped so far
    skipped: jax.Array  # [] int32, consecutive non-finite updates
    skipped_total: jax.Array  # [] int32


def _adam(lr, b1, b2, eps, weight_decay, clip) -> optax.GradientTransformation:
    return optax.chain(
        optax.clip_by_global_norm(clip),
        optax.add_decayed_weights(weight_decay),
        optax.scale_by_adam(b1=b1, b2=b2, eps=eps),
        optax.scale_by_learning_rate(lr),
    )


def optimizers(config: ExperimentConfig, total_updates: int):
    """(tdm optimiser, qt optimiser) from paper Table 4."""
    t, q = config.tdm, config.qt
    tdm_opt = _adam(t.lr, t.adam_b1, t.adam_b2, t.adam_eps, t.weight_decay, t.grad_clip)
    qt_lr = optax.linear_schedule(q.lr, 0.0, max(int(total_updates), 1)) if q.lr_decay else q.lr
    qt_opt = _adam(qt_lr, q.adam_b1, q.adam_b2, q.adam_eps, q.weight_decay, q.grad_clip)
    return tdm_opt, qt_opt


def init_learner(config: ExperimentConfig, tdm_spec, qt_spec, key: jax.Array,
                 total_updates: int) -> Learner:
    k_tdm, k_qt = jax.random.split(key)
    params = {"tdm": tdm.init(tdm_spec, k_tdm), "qt": qt.init(qt_spec, k_qt),
              "obs_norm": normalizer.init(tdm_spec.obs_size)}
    tdm_opt, qt_opt = optimizers(config, total_updates)
    zero = jnp.zeros((), jnp.int32)
    return Learner(
        params=params,
        target_qt=jax.tree.map(jnp.copy, params["qt"]),
        opt_tdm=tdm_opt.init(params["tdm"]),
        opt_qt=qt_opt.init(params["qt"]),
        updates=zero,
        skipped=zero,
        skipped_total=zero,
    )


def observe(learner: Learner, obs: jax.Array) -> Learner:
    """Merge newly collected observations `[..., M]` into the running statistics."""
    stats = normalizer.update(learner.params["obs_norm"], obs)
    return learner.replace(params=dict(learner.params, obs_norm=stats))


def model_inputs(config: ExperimentConfig, stats, batch: dict, keys: tuple[str, ...]) -> dict:
    """`batch` with the observation entries `keys` normalised when `agent.obs_norm` is on."""
    if not config.agent.obs_norm:
        return batch
    return dict(batch, **{k: normalizer.normalize(stats, batch[k]) for k in keys})


def _all_finite(*trees) -> jax.Array:
    leaves = [x for t in trees for x in jax.tree.leaves(t)]
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))


def update_step(config: ExperimentConfig, tdm_spec, qt_spec, total_updates: int,
                learner: Learner, buffer: replay.Buffer, key: jax.Array):
    """One update: sample, TDM step (eq. 8), QT step (eq. 9), EMA target every k updates.

    Returns (learner, metrics) with scalar metrics: tdm_loss, state_loss, reward_loss, qt_loss,
    tdm_grad_norm, qt_grad_norm, skipped (1.0 when this update was not applied).
    """
    tdm_opt, qt_opt = optimizers(config, total_updates)
    k_seg, k_tdm, k_nstep, k_qt = jax.random.split(key, 4)
    params = learner.params
    metrics: dict[str, jax.Array] = {}
    new_tdm, new_opt_tdm = params["tdm"], learner.opt_tdm
    new_qt, new_opt_qt = params["qt"], learner.opt_qt
    finite = jnp.ones((), jnp.bool_)

    if config.agent.uses_tdm:
        seg = replay.sample_segments(buffer, k_seg, config.tdm.batch_size, config.tdm.context_steps,
                                     config.train.replay_sampling)
        seg = model_inputs(config, params["obs_norm"], seg, ("obs",))
        (loss, aux), grads = jax.value_and_grad(
            lambda p: tdm.loss(tdm_spec, p, seg, k_tdm), has_aux=True)(params["tdm"])
        upd, new_opt_tdm = tdm_opt.update(grads, learner.opt_tdm, params["tdm"])
        new_tdm = optax.apply_updates(params["tdm"], upd)
        finite &= _all_finite(loss, grads)
        metrics.update(tdm_loss=loss, tdm_grad_norm=optax.global_norm(grads),
                       state_loss=aux["state_mse"], reward_loss=aux["reward_nll"])

    if config.agent.uses_qt:
        batch = replay.sample_nstep(buffer, k_nstep, config.qt.batch_size, config.qt.n_step,
                                    config.agent.discount, config.train.replay_sampling)
        batch = model_inputs(config, params["obs_norm"], batch, ("obs", "next_obs"))
        (loss, _), grads = jax.value_and_grad(
            lambda p: qt.loss(qt_spec, p, learner.target_qt, batch, k_qt), has_aux=True)(params["qt"])
        upd, new_opt_qt = qt_opt.update(grads, learner.opt_qt, params["qt"])
        new_qt = optax.apply_updates(params["qt"], upd)
        finite &= _all_finite(loss, grads)
        metrics.update(qt_loss=loss, qt_grad_norm=optax.global_norm(grads))

    def keep_if_finite(new, old):
        return jax.tree.map(lambda n, o: jnp.where(finite, n, o), new, old)

    new_params = dict(params, **keep_if_finite({"tdm": new_tdm, "qt": new_qt},
                                               {"tdm": params["tdm"], "qt": params["qt"]}))
    updates = learner.updates + 1
    target = learner.target_qt
    if config.agent.uses_qt:
        do_ema = finite & (updates % config.qt.target_update_every == 0)
        ema = qt.ema(target, new_params["qt"], config.qt.ema_tau)
        target = jax.tree.map(lambda e, t: jnp.where(do_ema, e, t), ema, target)
    skipped = (~finite).astype(jnp.int32)
    learner = learner.replace(
        params=new_params,
        target_qt=target,
        opt_tdm=keep_if_finite(new_opt_tdm, learner.opt_tdm),
        opt_qt=keep_if_finite(new_opt_qt, learner.opt_qt),
        updates=updates,
        skipped=jnp.where(finite, 0, learner.skipped + 1),
        skipped_total=learner.skipped_total + skipped,
    )
    metrics["skipped"] = skipped.astype(jnp.float32)
    return learner, metrics


# The metrics of an update, each with its column in the run's logs (metrics.csv, TensorBoard).
# A training iteration reports the mean over its updates, or for a count the sum (an integer
# column); a model the agent does not train reports NaN.
METRIC_COLUMNS = {"tdm_loss": "tdm_loss", "state_loss": "state_loss", "reward_loss": "reward_loss",
                  "qt_loss": "qt_loss", "tdm_grad_norm": "tdm_grad_norm",
                  "qt_grad_norm": "qt_grad_norm", "skipped": "skipped_updates"}
METRIC_NAMES = tuple(METRIC_COLUMNS)
COUNTS = ("skipped",)


def iteration_metrics(metrics: dict[str, jax.Array] | None) -> dict[str, jax.Array]:
    """One iteration's metrics from those of its updates (stacked [U]; None: it made none)."""
    def one(k):
        v = (metrics or {}).get(k)
        if v is None:
            return jnp.full((), 0.0 if k in COUNTS else jnp.nan, jnp.float32)
        return jnp.sum(v) if k in COUNTS else jnp.mean(v)

    return {k: one(k) for k in METRIC_NAMES}
