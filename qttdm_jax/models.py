"""The models of a config: their specs, and the planner's view of them (`planner.Models`)."""

from __future__ import annotations

import jax

from qttdm_jax import checks, normalizer, planner, qt, tdm
from qttdm_jax.config import ExperimentConfig


def make_specs(config: ExperimentConfig, obs_size: int, action_size: int):
    """(TDMSpec, QTSpec) for an environment with these sizes."""
    return (tdm.TDMSpec.from_config(config, obs_size, action_size),
            qt.QTSpec.from_config(config, obs_size, action_size))


def make_models(config: ExperimentConfig, tdm_spec, qt_spec) -> planner.Models:
    """The planner sees the TDM and the QT only through these functions of `params`
    (`{"tdm": ..., "qt": ..., "obs_norm": ...}`: `update.Learner.acting_params`)."""
    if config.agent.attention == "cudnn":  # else a RuntimeError deep inside the first trace
        checks.require(jax.default_backend() == "gpu", "agent.attention", "cudnn",
                       f"einsum or xla on this {jax.default_backend()} backend (cudnn needs an "
                       "NVIDIA GPU)")
        # its fused kernels take half precision only
        checks.require(config.agent.compute_dtype == "bfloat16", "agent.compute_dtype",
                       config.agent.compute_dtype, "bfloat16 with agent.attention=cudnn")
    use_cache = config.planner.use_kv_cache

    def rollout(params, obs0, action_bins):
        return tdm.rollout(tdm_spec, params["tdm"], obs0, action_bins, use_cache=use_cache)

    def rollout_init(params, batch, horizon):
        return tdm.rollout_init(tdm_spec, params["tdm"], batch, horizon)

    def rollout_step(params, cache, obs, action_bins):
        return tdm.rollout_step(tdm_spec, params["tdm"], cache, obs, action_bins)

    def greedy(params, obs, key, random_prob):
        return qt.greedy(qt_spec, params["qt"], obs, key=key, random_prob=random_prob)

    def normalize(params, obs):
        return normalizer.normalize(params["obs_norm"], obs)

    return planner.Models(rollout=rollout, rollout_init=rollout_init, rollout_step=rollout_step,
                          greedy=greedy, num_bins=config.agent.num_bins,
                          normalize=normalize if config.agent.obs_norm else None)
