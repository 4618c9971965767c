"""What a trained run's episodes say about mw-hammer (RESULTS.md).

    python results/hammer_probe.py runs/study-mid-hammer/mw-hammer/qt-tdm/run

Loads the run's newest checkpoint (seed 0) and prints, per block of episodes of its replay buffer,
the stages of metaworld 3.0.0's hammer reward (`SawyerHammerEnvV3.compute_reward`, "v2"): how
near the hand comes to the hammer's handle, how often the hammer is lifted 2 cm off the table, how
near its head comes to the nail, and the nail's travel (success). A probe for one study, kept
beside its results; not part of the package.
"""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp

import envs
from experiments.runlog import read_run_config
from experiments.runner import restore_run
from qttdm_jax import bins
from qttdm_jax.train import make_train

GRIP = 3  # action dimension 3 closes the gripper; obs: hand 0:3, opening 3, hammer 4:7, quat 7:11
HEAD = jnp.array([0.16, 0.06, 0.0])  # hammer body to head, as compute_reward offsets it
HANDLE = 0.14  # SawyerHammerEnvV3.HAMMER_HANDLE_LENGTH
SETTLED = 2  # decisions after a reset by which the hammer rests on the table


def main(out: Path, blocks: int = 6) -> None:
    _, config, seeds = read_run_config(out)
    env = envs.make(config.task, **config.env.overrides())
    trainer = make_train(config, env)
    states, _ = restore_run(trainer, trainer, seeds, out / "checkpoints", print)
    buf = jax.tree_util.tree_map(lambda x: x[0], states.buffer)
    n = int(buf.count)
    print(f"{n} episodes in the replay buffer")
    edges = [round(i * n / blocks) for i in range(blocks + 1)]
    for lo, hi in zip(edges, edges[1:]):
        o = buf.obs[lo:hi]
        hand, hammer, goal = o[..., 0:3], o[..., 4:7], o[..., 36:39]
        # to the handle as the grab reward measures it: any x along its 14 cm counts as on it
        gap = hand - hammer
        gap = gap.at[..., 0].set(jnp.where(jnp.abs(gap[..., 0]) < HANDLE / 2, 0.0, gap[..., 0]))
        reach = jnp.linalg.norm(gap, axis=-1).min(-1)
        # the hammer is placed at z = 0 and settles on the table (z = 0.028) in the first steps
        lift = (hammer[:, SETTLED:, 2] - hammer[:, SETTLED:SETTLED + 1, 2]).max(-1)
        head = jnp.linalg.norm(hammer + HEAD - goal, axis=-1).min(-1)
        grip = bins.from_bins(buf.action_bins[lo:hi, :, GRIP], config.agent.num_bins)
        print(f"episodes {lo}-{hi}: return {float(buf.episode_return[lo:hi].mean()):6.1f} | hand to "
              f"handle closest {float(reach.mean()):.3f} m (< 3 cm in "
              f"{float((reach < 0.03).mean()):4.0%}) | hammer lifted 2 cm in "
              f"{float((lift > 0.02).mean()):4.0%} | head to nail closest {float(head.mean()):.3f} m"
              f" | gripper action {float(grip.mean()):+.2f}")


if __name__ == "__main__":
    main(Path(sys.argv[1]).absolute())
