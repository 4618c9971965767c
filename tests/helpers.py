"""What several test modules share: a run small enough to train in about a minute, the command
line that starts it, CSV reading, the subprocess environment, random parameter trees."""

import csv
import math
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np
from scipy.special import erf

ROOT = Path(__file__).resolve().parents[1]

# `--set` overrides of a tiny run: 40-decision episodes (160 env steps at action repeat 4), 2 of
# them random, evaluations every 480 env steps (2 episodes), checkpoints every 2 episodes.
SMALL = [
    "env.episode_env_steps=160", "train.seed_steps=80", "train.eval_every=480",
    "train.eval_episodes=2", "train.checkpoint_every=2", "tdm.context_steps=4",
    "tdm.batch_size=8", "qt.batch_size=8", "planner.num_samples=16", "planner.num_qt_samples=2",
    "planner.iterations=2", "planner.num_elites=4", "agent.num_bins=16",
]


def args_for(out, *extra, steps=960, task="reacher-easy", agent="qt-tdm", seeds=1, sets=SMALL):
    """`python -m experiments.train` arguments of a SMALL run."""
    a = ["--task", task, "--agent", agent, "--seeds", str(seeds), "--env-steps", str(steps),
         "--preset", "tiny", "--out", str(out), "--no-progress"]
    for s in sets:
        a += ["--set", s]
    return a + list(extra)


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def subprocess_env(**extra):
    env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
    env.update(extra)
    return env


def random_params(init, spec, seed=0, scale=0.5):
    """Every leaf of `init(spec, key)` drawn N(0, scale^2): zero init would hide wiring."""
    rng = np.random.default_rng(seed)
    shapes = jax.eval_shape(lambda k: init(spec, k), jax.random.key(0))
    return jax.tree.map(lambda s: (scale * rng.standard_normal(s.shape)).astype(np.float32),
                        shapes)


def numpy_gpt(spec, params, x):
    """minGPT forward in float64 numpy: pos, [LN], (x + attn(LN x)), (x + mlp(LN x)), LN_f."""
    p = jax.tree.map(lambda a: np.asarray(a, np.float64), params)
    x = np.asarray(x, np.float64)
    B, T, D = x.shape
    H, hd = spec.n_head, spec.head_dim

    def ln(q, v):
        mu = v.mean(-1, keepdims=True)
        var = ((v - mu) ** 2).mean(-1, keepdims=True)
        return (v - mu) / np.sqrt(var + 1e-5) * q["scale"] + q["bias"]

    h = x + p["pos"][:T]
    if spec.input_ln:
        h = ln(p["ln_in"], h)
    for l in range(spec.n_layer):
        b = jax.tree.map(lambda a: a[l], p["blocks"])
        qkv = ln(b["ln1"], h) @ b["qkv"]["w"] + b["qkv"]["b"]
        q, k, v = (qkv[..., i * D:(i + 1) * D].reshape(B, T, H, hd) for i in range(3))
        y = np.zeros((B, T, H, hd))
        for bi in range(B):
            for hi in range(H):
                for t in range(T):
                    s = k[bi, :t + 1, hi] @ q[bi, t, hi] / math.sqrt(hd)
                    w = np.exp(s - s.max())
                    y[bi, t, hi] = (w / w.sum()) @ v[bi, :t + 1, hi]
        h = h + y.reshape(B, T, D) @ b["proj"]["w"] + b["proj"]["b"]
        m = ln(b["ln2"], h) @ b["fc"]["w"] + b["fc"]["b"]
        m = 0.5 * m * (1 + erf(m / math.sqrt(2)))  # exact GELU (torch.nn.GELU)
        h = h + m @ b["out"]["w"] + b["out"]["b"]
    return ln(p["ln_f"], h)


def state_from_physics(env, qpos, qvel, *, time=0.0, qacc_warmstart=None, act=None, target=None):
    """The state of DMC env `env` (unwrapped) whose physics is the given MuJoCo state, after
    dm_control's forward pass: what dm_control's `physics.set_state` + `after_reset` give.

    qacc_warmstart [nv] is the solver's starting point (zero as after a reset if None); `target`
    is the reacher's target (x, y). Reward and success are 0, as after a reset."""
    import jax.numpy as jnp
    from mujoco import mjx

    from envs.core import initial_state
    from envs.dmc.common import step1

    m = env.mjx_model
    d = mjx.make_data(m)
    d = d.replace(qpos=jnp.asarray(qpos, d.qpos.dtype), qvel=jnp.asarray(qvel, d.qvel.dtype),
                  time=jnp.asarray(time, d.time.dtype))
    if qacc_warmstart is not None:
        d = d.replace(qacc_warmstart=jnp.asarray(qacc_warmstart, d.qacc_warmstart.dtype))
    if act is not None and m.na:
        d = d.replace(act=jnp.asarray(act, d.act.dtype))
    d = step1(m, d)
    if target is not None:  # the reacher's target lives in the model part of its data
        xy = jnp.asarray(target, jnp.float32)[:2]
        d = env._with_target(d, jnp.concatenate([xy, jnp.full((1,), env._target_z)]))
    return initial_state(d, env._observe(d))


# ---- the README's commands --------------------------------------------------------------
README = (ROOT / "README.md").read_text()

# Appended to every training command: a budget and model that train in about a minute. The
# README's own --set entries come after these, so they still win.
SHRINK = ["--preset", "tiny", "--no-progress", "--no-tensorboard"] + [
    a for s in SMALL for a in ("--set", s)]


def readme_commands(section: str | None = None) -> list[str]:
    """Every `python -m experiments.X ...` of the README's bash blocks (of one section)."""
    text = README
    if section is not None:
        start = text.index(section)
        end = text.find("\n## ", start + len(section))
        text = text[start:end if end > 0 else None]
    cmds = []
    for block in re.findall(r"```bash\n(.*?)```", text, re.S):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split(" #")[0].strip()
            for part in line.split("&&"):
                part = part.strip()
                if part.startswith("python -m experiments."):
                    cmds.append(part)
    return cmds


def shrunk(cmd: str) -> list[str]:
    argv = shlex.split(cmd)
    module = argv[2]
    if module == "experiments.train" and "--list-tasks" not in argv:
        steps = 1280 if "--resume" in argv else 960
        extra = [] if "--resume" in argv else SHRINK
        horizon = [a.split("=")[1] for a in argv if a.startswith("planner.horizon=")]
        if horizon:  # the TDM's context must hold the planning horizon
            extra = extra + ["--set", f"tdm.context_steps={int(horizon[0])}"]
        # the README's own --set entries stay last, so they win; the budget is ours
        return [sys.executable] + argv[1:3] + extra + argv[3:] + ["--env-steps", str(steps)]
    return [sys.executable] + argv[1:]


def run(argv, cwd, **env):
    res = subprocess.run(argv, cwd=cwd, env=subprocess_env(**env), capture_output=True, text=True,
                         timeout=1800)
    assert res.returncode == 0, (argv, res.stderr[-3000:])
    return res


class SetUpRun(NamedTuple):
    argv: list[str]
    result: subprocess.CompletedProcess
    run_dir: Path


def run_set_up_command(tmp_path, cache) -> "SetUpRun":
    """The README's set-up training command, shrunk, run from `tmp_path` with its relative
    --out and an empty compilation cache `cache`; checks its checkpoints and evaluations."""
    (cmd,) = readme_commands("## Set-up")
    argv = shrunk(cmd)
    out = Path(argv[argv.index("--out") + 1])
    assert not out.is_absolute()  # the README's form, which once crashed at its first checkpoint
    res = run(argv, tmp_path, QTTDM_COMPILE_CACHE=str(cache))
    run_dir = tmp_path / out
    assert sorted(p.name for p in (run_dir / "checkpoints").iterdir() if p.name.isdigit()) == ["4", "6"]
    assert (run_dir / "eval.csv").read_text().count("\n") == 1 + 2 * 2
    return SetUpRun(argv, res, run_dir)
