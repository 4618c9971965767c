"""Random-actions references: a task's episodes of uniform random actions, and the file
(`OUT/<task>/random.json`) in which a study keeps them for its table and plot draws them from.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

COLUMNS = ("returns", "successes")  # per episode: its return, its last step's success


def random_reference(task: str, episodes: int, seed: int = 0, hold: tuple[int, float] | None = None,
                     **env_overrides) -> dict:
    """Returns and last-step successes of `episodes` episodes of uniform random actions.

    The env is `envs.make(task, **env_overrides)` with its wrappers (action repeat, episode
    limit), run as one jitted, vmapped `lax.scan`: the simulator alone, no agent code.
    `hold=(dim, value)` keeps action dimension `dim` at `value` (e.g. a gripper held closed)
    and draws the others at random, which tells what one dimension alone is worth.
    """
    import jax

    import envs

    env = envs.make(task, **env_overrides)
    if hold is not None:
        from qttdm_jax import checks

        pair = isinstance(hold, (tuple, list)) and len(hold) == 2
        dim, value = hold if pair else (None, None)
        checks.require(pair and checks.is_int(dim) and 0 <= dim < env.action_size
                       and checks.TYPES[float][0](value) and -1.0 <= value <= 1.0, "hold", hold,
                       f"(dim, value) with dim in 0..{env.action_size - 1} and value in [-1, 1]")

    def episode(key):
        k_reset, k_act = jax.random.split(key)

        def step(state, k):
            a = jax.random.uniform(k, (env.action_size,), minval=-1.0, maxval=1.0)
            if hold is not None:
                a = a.at[hold[0]].set(hold[1])
            state = env.step(state, a)
            return state, (state.reward, state.info["success"])

        _, (rewards, success) = jax.lax.scan(step, env.reset(k_reset),
                                             jax.random.split(k_act, env.episode_length))
        return rewards.sum(), success[-1]

    keys = jax.random.split(jax.random.PRNGKey(seed), episodes)
    ret, succ = jax.jit(jax.vmap(episode))(keys)
    return {"task": task, "episodes": episodes, "returns": np.asarray(ret).tolist(),
            "successes": np.asarray(succ).tolist(), "env": env_overrides,
            **({"hold": list(hold)} if hold is not None else {})}


def episodes_env(env: dict) -> dict:
    """Env overrides as a reference is keyed by them: JSON values, without workers (which do not
    change the episodes)."""
    return {k: v for k, v in json.loads(json.dumps(env)).items() if k != "workers"}


def read(path: Path, columns: tuple[str, ...] = COLUMNS) -> dict:
    """The reference in `path`: its "task" (None if unnamed), "env" overrides (but workers,
    which do not change the episodes), "episodes" and each of `columns` as a 1-D float array.
    ValueError naming the file when it is not a reference."""
    try:
        ref = json.loads(Path(path).read_text())
        out = {"task": ref.get("task"), "env": episodes_env(ref.get("env") or {})}
        for column in columns:
            values = np.asarray(ref[column], dtype=np.float64)
            if values.ndim != 1 or not values.size or not np.isfinite(values).all():
                raise ValueError(f"{column} is not a list of finite numbers")
            out[column] = values
        # the episode count is each column's length, and the file's own count if it gives one
        out["episodes"] = ref.get("episodes", out[columns[0]].size if columns else None)
        if any(out[c].size != out["episodes"] for c in columns):
            raise ValueError(f"episodes {ref.get('episodes')!r} and {', '.join(columns)} of "
                             f"{' and '.join(str(out[c].size) for c in columns)} disagree")
    except (OSError, KeyError, TypeError, ValueError, AttributeError) as e:
        raise ValueError(f"{path} is not a random reference ({type(e).__name__}: {e})") from None
    return out


def summary(ref: dict) -> tuple[str, str]:
    """A reference's return (mean +- std) and success rate ("-" without successes), as the
    outputs give them."""
    return (f"{np.mean(ref['returns']):.1f} +- {np.std(ref['returns']):.1f}",
            f"{100 * np.mean(ref['successes']):.0f}%" if "successes" in ref else "-")
