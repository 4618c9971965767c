"""`env.simulator=mujoco` (envs/dmc/host.py) against dm_control itself and against the MJX ports.

Reference: `dm_control.suite.load(domain, task)` stepping the same MuJoCo state with the same
actions. Both run MuJoCo C in float64 through dm_control's task code, so observations agree
exactly once rounded to float32 and rewards to the float32 sum of the repeat.
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from dm_control import suite
from dm_control.rl.control import flatten_observation

import envs
from envs import registry
from envs.core import AutoReset
from envs.dmc.host import _STATE, _as_bits, _from_bits
from experiments import train as cli
from helpers import args_for, read_csv

NAMES = ["walker-walk", "cheetah-run", "reacher-easy"]


def _flat(observation) -> np.ndarray:
    return flatten_observation(observation)["observations"].astype(np.float32)


def _dm_at(name: str, state) -> "suite.control.Environment":
    """A dm_control env put in the MuJoCo state (and reacher target) of our `state.data`."""
    dm = suite.load(*name.split("-"), task_kwargs={"random": 1})
    dm.reset()
    m, d = dm.physics.model.ptr, dm.physics.data.ptr
    mujoco.mj_setState(m, d, _from_bits(np.asarray(state.data["state"])), _STATE)
    if name == "reacher-easy":
        dm.physics.named.model.geom_pos["target", :2] = _from_bits(np.asarray(state.data["model"]))
    mujoco.mj_step1(m, d)  # the stage dm_control's legacy step keeps current
    return dm


@pytest.mark.parametrize("name", NAMES)
def test_reset_replays_dm_control_from_its_draws(name):
    base = envs.make(name, simulator="mujoco").unwrapped
    dm = suite.load(*name.split("-"), task_kwargs={"random": 5})
    rs = np.random.RandomState(5)  # the stream dm_control's reset draws from
    reset = jax.jit(lambda d: base._reset_call(d, jnp.ones((), jnp.bool_)))
    for _ in range(4):
        draws = rs.uniform(base.port.init_low, base.port.init_high)
        ref = _flat(dm.reset().observation)
        obs = np.asarray(reset(jnp.asarray(draws, jnp.float32))[2])
        # the only difference is the draws' rounding to float32
        np.testing.assert_allclose(obs, ref, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("name", NAMES)
def test_reset_and_steps_equal_dm_controls_own_episode(name):
    """From dm_control's reset draws (float64, on the host side) on: the same float64 MuJoCo
    state as dm_control's own environment after every decision, which never sets a state."""
    base = envs.make(name, simulator="mujoco").unwrapped
    dm = suite.load(*name.split("-"), task_kwargs={"random": 9})
    draws = np.random.RandomState(9).uniform(base.port.init_low, base.port.init_high)
    dm.reset()
    state, model, _ = base._host_reset(draws[None], np.ones(1, bool))
    rng = np.random.RandomState(2)
    repeat = registry.spec(name).action_repeat
    ref = np.empty(mujoco.mj_stateSize(dm.physics.model.ptr, _STATE))
    for _ in range(40):
        action = rng.uniform(-1, 1, (1, base.action_size)).astype(np.float32)
        state, obs, reward, *_ = base._host_step(repeat, state, model, action)
        total = sum(dm.step(action[0]).reward for _ in range(repeat))
        mujoco.mj_getState(dm.physics.model.ptr, dm.physics.data.ptr, ref, _STATE)
        np.testing.assert_array_equal(_from_bits(state[0]), ref)
        assert abs(float(reward[0]) - total) <= 1e-6 * repeat


@pytest.mark.parametrize("name", NAMES)
def test_a_trajectory_equals_dm_control_stepping_the_same_state(name):
    env = envs.make(name, simulator="mujoco")
    state = env.reset(jax.random.key(0))
    dm = _dm_at(name, state)
    step = jax.jit(env.step)
    rng = np.random.RandomState(0)
    for _ in range(30):
        action = rng.uniform(-1, 1, env.action_size).astype(np.float32)
        state = step(state, action)
        reward = 0.0
        for _ in range(env.action_repeat):
            ts = dm.step(action)
            reward += ts.reward
        np.testing.assert_array_equal(np.asarray(state.obs), _flat(ts.observation))
        assert abs(float(state.reward) - reward) <= 1e-6 * env.action_repeat
        if name == "reacher-easy":
            assert float(state.info["success"]) == float(ts.reward > 0)
    if name == "reacher-easy":
        # random actions rarely touch the target, so the comparison above is mostly at 0: put the
        # target on the finger, and the next step must be a success in both
        finger = dm.physics.named.data.geom_xpos["finger", :2].astype(np.float64)
        state = state.replace(data={**state.data, "model": jnp.asarray(_as_bits(finger))})
        dm.physics.named.model.geom_pos["target", :2] = finger
        action = np.zeros(env.action_size, np.float32)
        state = step(state, action)
        ts = [dm.step(action) for _ in range(env.action_repeat)][-1]
        assert ts.reward > 0
        assert float(state.info["success"]) == 1.0
        np.testing.assert_array_equal(np.asarray(state.obs), _flat(ts.observation))


# compiling each MJX port costs 15-35 s on 2 cores: the default run checks the cheapest one
@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n != "reacher-easy"
                                  else n for n in NAMES])
def test_same_key_same_episode_as_the_mjx_port(name):
    host, port = envs.make(name, simulator="mujoco"), envs.make(name)
    key = jax.random.key(3)
    a, b = host.reset(key), jax.jit(port.reset)(key)
    # cheetah's reset settles for 200 physics steps, MJX's in float32: on one CPU its velocities
    # came 1.9e-5 apart from MuJoCo C's float64 (and within 1e-5 on another)
    np.testing.assert_allclose(np.asarray(a.obs), np.asarray(b.obs), rtol=1e-5, atol=5e-5)
    action = jnp.full((host.action_size,), 0.3)
    a, b = host.step(a, action), jax.jit(port.step)(b, action)
    # MJX runs in float32 (tests/test_envs_dmc.py bounds the ports against dm_control)
    np.testing.assert_allclose(np.asarray(a.obs), np.asarray(b.obs), rtol=1e-3, atol=1e-3)


def test_vmapped_autoreset_scan_equals_lanes_stepped_one_by_one():
    """Batched, in a scan, through episode ends: each lane as if stepped alone."""
    env = AutoReset(envs.make("cheetah-run", simulator="mujoco", episode_env_steps=24))
    keys = jax.random.split(jax.random.key(1), 3)
    actions = jax.random.uniform(jax.random.key(2), (10, 3, env.action_size), minval=-1, maxval=1)

    def run(states, acts):
        def body(s, a):
            s = jax.vmap(env.step)(s, a)
            return s, (s.obs, s.reward, s.done)
        return jax.lax.scan(body, states, acts)[1]

    obs, rewards, dones = jax.jit(run)(jax.vmap(env.reset)(keys), actions)
    assert np.asarray(dones).sum() == 3 * 1  # one episode end per lane (6 decisions each)
    for lane in range(3):
        s = env.reset(keys[lane])
        for t in range(10):
            s = env.step(s, actions[t, lane])
            np.testing.assert_array_equal(np.asarray(s.obs), np.asarray(obs[t, lane]))
            assert float(s.reward) == float(rewards[t, lane])


def _diverged(state, lane=None):
    """`state` with a huge velocity (in `lane` of a batch): MuJoCo's bad-acceleration check fires."""
    bits = np.array(np.asarray(state.data["state"]))
    row = bits if lane is None else bits[lane]
    values = _from_bits(row).copy()
    values[1 + 9:1 + 18] = 1e30  # walker: time, qpos [9], qvel [9], ...
    row[:] = values.view(np.int32)
    return state.replace(data=dict(state.data, state=jnp.asarray(bits)))


def test_diverged_physics_ends_the_episode_and_stays_flagged_until_a_reset():
    env = envs.make("walker-walk", simulator="mujoco")
    start = env.reset(jax.random.key(0))
    nxt = env.step(_diverged(start), jnp.zeros(env.action_size))
    assert bool(nxt.info["physics_error"]) and bool(nxt.done) and not bool(nxt.truncated)
    assert float(nxt.reward) == 0.0
    np.testing.assert_array_equal(np.asarray(nxt.obs), np.asarray(start.obs))  # the last finite
    again = env.step(nxt, jnp.zeros(env.action_size))  # as MJX: flagged until a reset
    assert bool(again.info["physics_error"]) and float(again.reward) == 0.0
    # two lanes diverging in one call are both flagged; the healthy lane is not
    lanes = jax.vmap(env.reset)(jax.random.split(jax.random.key(1), 3))
    bad = _diverged(_diverged(lanes, 0), 2)
    out = jax.vmap(env.step)(bad, jnp.zeros((3, env.action_size)))
    assert np.asarray(out.info["physics_error"]).tolist() == [True, False, True]
    assert float(out.reward[1]) > 0 and float(out.reward[0]) == float(out.reward[2]) == 0.0


def _moving(state, speed):
    """`state` with the walker's joint velocities set along a fixed direction, times `speed`."""
    values = _from_bits(np.asarray(state.data["state"])).copy()
    values[1 + 9:1 + 18] = np.random.RandomState(0).standard_normal(9) * speed
    return state.replace(data=dict(state.data, state=jnp.asarray(values.view(np.int32))))


def test_an_error_inside_a_fused_repeat_keeps_the_earlier_steps_as_the_loop_does():
    """`step_repeat` (one host call per decision) against ActionRepeat's loop of single steps,
    on walker states whose physics fails at the second or third control step: the decision
    keeps the reward of the steps before the error and their last observation, and is flagged."""
    base = envs.make("walker-walk", simulator="mujoco").unwrapped
    start = base.reset(jax.random.key(0))
    action = jnp.asarray(np.random.RandomState(1).uniform(-1, 1, base.action_size), jnp.float32)
    # the first failing control step falls as the speed rises (none at 100, the first at 1000)
    first_error = {}
    for speed in np.geomspace(100, 1000, 25):
        s = _moving(start, speed)
        for t in range(4):
            s = base.step(s, action)
            if bool(s.info["physics_error"]):
                first_error.setdefault(t, speed)
                break
    assert {1, 2} <= set(first_error), first_error
    for t in (1, 2):
        state = _moving(start, first_error[t])
        for repeat in (t + 1, t + 2):  # the error at the last control step, and before it
            s, total = state, 0.0
            for _ in range(repeat):
                s = base.step(s, action)
                total += float(s.reward)
            fused = base.step_repeat(state, action, repeat)
            assert bool(fused.info["physics_error"]) and bool(fused.done)
            assert float(fused.reward) > 0 and abs(float(fused.reward) - total) <= 1e-6 * repeat
            np.testing.assert_array_equal(np.asarray(fused.obs), np.asarray(s.obs))
            assert np.all(np.isfinite(np.asarray(fused.obs)))
            again = base.step(fused, action)  # the state stays bad until a reset
            assert bool(again.info["physics_error"]) and float(again.reward) == 0.0


def test_bad_simulator_names_the_accepted_values():
    with pytest.raises(ValueError, match="simulator='gpu'.*accepted values are mjx, mujoco"):
        envs.make("walker-walk", simulator="gpu")
    with pytest.raises(ValueError, match="'simulator'.*accepted keys"):
        envs.make("mw-hammer", simulator="mujoco")


@pytest.mark.slow  # three small training runs, about 2 minutes
def test_a_run_on_mujoco_c_trains_and_resumes_exactly(tmp_path):
    """The simulator's state travels in the checkpoint: a run stopped at 480 env steps and
    resumed to 960 equals one run of 960."""
    sets = ("--set", "env.simulator=mujoco")
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    assert cli.main(args_for(whole, *sets, steps=960)) == 0
    assert cli.main(args_for(parts, *sets, steps=480)) == 0
    assert cli.main(["--out", str(parts), "--resume", "--env-steps", "960", "--no-progress"]) == 0
    rows = read_csv(whole / "metrics.csv")
    assert len(rows) == 6 and all(float(r["tdm_loss"]) > 0 for r in rows[1:])
    assert read_csv(parts / "metrics.csv") == rows
    assert read_csv(parts / "eval.csv") == read_csv(whole / "eval.csv") != []


_CACHE_SCRIPT = """
import json, os, sys
import jax, jax.numpy as jnp
jax.config.update("jax_compilation_cache_dir", sys.argv[2])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
import envs
env = envs.make(sys.argv[1], **json.loads(sys.argv[3]))
state = jax.jit(env.reset)(jax.random.PRNGKey(0))
jax.block_until_ready(jax.jit(env.step)(state, jnp.zeros(env.action_size)))
print(json.dumps({"host_callbacks": env.unwrapped.host_callbacks,
                  "stored": sorted(os.listdir(sys.argv[2]))}))
"""


@pytest.mark.parametrize("task, overrides", [("reacher-easy", {}),
                                             ("reacher-easy", {"simulator": "mujoco"}),
                                             ("mw-reach-wall", {})])
def test_host_callbacks_says_which_envs_jax_will_not_cache(task, overrides, tmp_path):
    """`host_callbacks` (which the run's "compiled in" line reports) against JAX itself: a
    stepping program is stored in the persistent cache exactly when it has no host callback."""
    import json
    import subprocess
    import sys

    from helpers import ROOT, subprocess_env

    res = subprocess.run([sys.executable, "-c", _CACHE_SCRIPT, task, str(tmp_path / "cache"),
                          json.dumps(overrides)], cwd=ROOT, env=subprocess_env(),
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    got = json.loads(res.stdout.strip().splitlines()[-1])
    stored = any(name.startswith("jit_step-") for name in got["stored"])
    assert stored == (not got["host_callbacks"]), got
