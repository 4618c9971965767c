"""What a trained run's models and behaviour say about mw-button-press-wall (RESULTS.md).

    python results/button_press_wall_probe.py runs/study2-long/mw-button-press-wall/qt-tdm/run

Loads the run's newest checkpoint (seed 0) and prints, from its replay buffer: how well the TDM
predicts the rewards of 4096 sampled segments (R^2), whether the TDM and the QT tell the gripper
action apart (predicted next gripper opening, Q over the gripper's bins), and what the agent did
(gripper action, hand-to-button distance) in its first and last episodes, and how close the
hand came to the button in each block of 125 episodes. A probe for one study,
kept beside its results; not part of the package.
"""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp

import envs
from experiments.runlog import read_run_config
from experiments.runner import restore_run
from qttdm_jax import bins, qt, replay, tdm, update
from qttdm_jax.train import make_train

GRIP = 3  # the gripper's action dimension; obs[3] is its opening, obs[0:3] the hand, obs[4:7] the button


def main(out: Path) -> None:
    _, config, seeds = read_run_config(out)
    env = envs.make(config.task, **config.env.overrides())
    trainer = make_train(config, env)
    states, _ = restore_run(trainer, trainer, seeds, out / "checkpoints", print)
    learner, buf = jax.tree_util.tree_map(lambda x: x[0], (states.learner, states.buffer))
    K = config.agent.num_bins
    batch = replay.sample_segments(buf, jax.random.PRNGKey(1), 4096, config.tdm.context_steps)
    batch = update.model_inputs(config, learner.obs_stats, batch, ("obs",))
    obs, acts, r = batch["obs"], batch["action_bins"], batch["reward"]

    def tdm_with_grip(b):
        a = acts if b is None else acts.at[..., GRIP].set(b)
        return tdm.forward(trainer.tdm_spec, learner.params["tdm"], obs[:, :-1], a)

    next_obs, pred = tdm_with_grip(None)
    mse = float(jnp.mean((pred - r) ** 2))
    print(f"reward per decision: mean {float(r.mean()):.3f}, var {float(r.var()):.4f}; TDM MSE "
          f"{mse:.4f}, R^2 {1 - mse / float(r.var()):.3f}")
    closed = acts[..., GRIP].astype(jnp.int32) > (K - 1) / 2
    print(f"reward after a closing / opening gripper action: true {float(r[closed].mean()):.3f} / "
          f"{float(r[~closed].mean()):.3f}, TDM {float(pred[closed].mean()):.3f} / "
          f"{float(pred[~closed].mean()):.3f}")
    d = obs[:, 1:, GRIP] - obs[:, :-1, GRIP]
    (close_obs, _), (open_obs, _) = tdm_with_grip(K - 1), tdm_with_grip(0)
    print(f"next gripper opening (normalised) with the gripper action set to close / open: TDM "
          f"{float(close_obs[..., GRIP].mean()):+.3f} / {float(open_obs[..., GRIP].mean()):+.3f}; "
          f"true change after closing / opening {float(d[closed].mean()):+.3f} / "
          f"{float(d[~closed].mean()):+.3f}")
    q = qt.q_values(trainer.qt_spec, learner.params["qt"], obs[:, -2], acts[:, -1])[0, :, GRIP]
    print(f"QT over the gripper's bins: Q(open bin 0) {float(q[:, 0].mean()):.2f}, Q(closed bin "
          f"{K - 1}) {float(q[:, -1].mean()):.2f}, mean argmax bin {float(q.argmax(-1).mean()):.1f}")
    n = int(buf.count)
    for lo, hi in ((0, 20), (n - 40, n)):
        o = buf.obs[lo:hi]
        dist = jnp.linalg.norm(o[..., 0:3] - o[..., 4:7], axis=-1)
        grip = bins.from_bins(buf.action_bins[lo:hi, :, GRIP], K)
        print(f"episodes {lo}-{hi}: return {float(buf.episode_return[lo:hi].mean()):.1f}, gripper "
              f"action mean {float(grip.mean()):+.2f}, hand-button distance at start "
              f"{float(dist[:, 0].mean()):.3f} m, closest {float(dist.min(-1).mean()):.3f} m, at end "
              f"{float(dist[:, -1].mean()):.3f} m")
    # how often the hand reaches the button, in blocks of 125 episodes (25K env steps)
    closest = jnp.linalg.norm(buf.obs[:n, :, 0:3] - buf.obs[:n, :, 4:7], axis=-1).min(-1)
    for lo in range(0, n, 125):
        c, ret = closest[lo:lo + 125], buf.episode_return[lo:lo + 125]
        print(f"episodes {lo}-{lo + len(c)}: closest approach within 5 cm in "
              f"{float((c < 0.05).mean()):.0%}, within 10 cm in {float((c < 0.10).mean()):.0%}, "
              f"median {float(jnp.median(c)):.3f} m; return {float(ret.mean()):.1f}")


if __name__ == "__main__":
    main(Path(sys.argv[1]).absolute())
