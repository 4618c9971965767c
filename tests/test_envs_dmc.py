"""The MJX ports of walker-walk, cheetah-run and reacher-easy against dm_control itself.

Reference: `dm_control.suite.load(domain, task)` (MuJoCo C, float64). Physics states are drawn
by dm_control's own reset followed by a random number of random actions; our env is put in the
same MuJoCo state (qpos, qvel, time, the solver's warm start and, for the reacher, the target)
and both take one control step with the same action. Resets are replayed: every reset of these
tasks is a function of uniform numbers that dm_control draws from its task's RandomState in a
fixed order, so we draw the same numbers from a RandomState with the same seed, build our
reset from them (`reset_with`) and compare with dm_control's reset. Our own sampling
(`sample_init`) is checked against the same ranges, and our resets' observation statistics
against dm_control's.

Tolerance: MJX computes in float32 (eps 1.2e-7). Positions and orientations are O(1),
velocities reach O(30) in these samples, and a control step is up to 10 physics steps through a
contact solver, so rounding differences grow with the stiff contact dynamics. Measured on these
samples (worst |ours - dm_control|): walker 1.8e-3 on a velocity of magnitude ~30 (1.2e-4
relative to max(1, |ref|)); cheetah 8e-5; reacher 1.4e-6; rewards <= 1e-6; cheetah's 200-step
reset 3.6e-4. We allow |err| <= tol + tol |ref| with tol 1e-3 for walker and cheetah (8x the worst
relative error) and 1e-4 for the contact-free reacher, and 1e-4 on rewards. For scale, what
dm_control itself observes when the trailing mj_step1 is left out (observations one sub-step
behind) differs by at least 8e-3 (walker) and 1.3e-3 (reacher) in every state tried, and by up
to 9e-3 in cheetah's reward (its observation is qpos/qvel, which do not lag).

Compile time dominates these tests on CPU, so every function is compiled once per task (module
cache) and with LLVM's optimisation level at 0 (`FAST_COMPILE`, XLA's own passes unchanged):
about 40% less compile time for the same computation up to float32 rounding.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from dm_control import suite
from dm_control.rl.control import flatten_observation

import envs
from helpers import state_from_physics

OBS_TOL = {"walker-walk": 1e-3, "cheetah-run": 1e-3, "reacher-easy": 1e-4}  # atol = rtol
REWARD_ATOL = 1e-4
FAST_COMPILE = {"xla_backend_optimization_level": 0}

SPECS = {
    # name: (domain, task, obs size, action size, paper action repeat, parity states, resets)
    # Cheetah's reset is 200 physics steps: by default 16 of dm_control's are replayed (which
    # with the draws' test pins the reset distribution down); the statistics test is slow.
    "walker-walk": ("walker", "walk", 24, 6, 2, 48, 1000),
    "cheetah-run": ("cheetah", "run", 17, 6, 4, 48, 16),
    "reacher-easy": ("reacher", "easy", 6, 2, 4, 64, 1000),
}
NAMES = list(SPECS)


def _flat(observation) -> np.ndarray:
    return flatten_observation(observation)["observations"]


def _compile(f, *args):
    return jax.jit(f).lower(*args).compile(FAST_COMPILE)


class Case:
    """One task: our env, dm_control's reference samples and our results (computed lazily)."""

    def __init__(self, name: str):
        self.name = name
        self.domain, self.task, self.obs_size, self.act_size, self.repeat, self.n, _ = SPECS[name]
        self.env = envs.make(name)
        self.base = self.env.unwrapped
        self.dm = suite.load(self.domain, self.task, task_kwargs={"random": 1})

    @functools.cached_property
    def samples(self) -> dict[str, np.ndarray]:
        """dm_control states (after its reset + random actions), an action, and the outcome."""
        rng = np.random.RandomState(7)
        dm, phys = self.dm, self.dm.physics
        out = {k: [] for k in ("qpos", "qvel", "time", "warm", "target", "action", "obs0",
                               "obs1", "reward")}
        for i in range(self.n):
            dm.reset()
            for _ in range(rng.randint(0, 150)):
                dm.step(rng.uniform(-1, 1, self.act_size))
            if self.domain == "reacher" and i % 2:
                # Put the target near the finger half of the time, so that the sparse reward
                # takes both values in the samples.
                finger = phys.named.data.geom_xpos["finger", :2]
                phys.named.model.geom_pos["target", :2] = finger + rng.uniform(-0.07, 0.07, 2)
                phys.forward()
            elif self.domain != "reacher" and i % 3 == 2:
                # Random actions from rest barely move: push a third of the states forward so
                # that the speed terms of the reward are exercised too.
                phys.named.data.qvel["rootx"] += rng.uniform(0, 12)
                phys.forward()
            out["qpos"].append(phys.data.qpos.copy())
            out["qvel"].append(phys.data.qvel.copy())
            out["time"].append(float(phys.data.time))
            out["warm"].append(phys.data.qacc_warmstart.copy())
            out["target"].append(phys.named.model.geom_pos["target", :2].copy()
                                 if self.domain == "reacher" else np.zeros(2))
            out["obs0"].append(_flat(dm.task.get_observation(phys)))
            action = rng.uniform(-1, 1, self.act_size)
            ts = dm.step(action)
            out["action"].append(action)
            out["obs1"].append(_flat(ts.observation))
            out["reward"].append(ts.reward)
        return {k: np.asarray(v) for k, v in out.items()}

    def _from_physics(self, qpos, qvel, time, warm, target):
        kw = {"target": target} if self.domain == "reacher" else {}
        return state_from_physics(self.base, qpos, qvel, time=time, qacc_warmstart=warm, **kw)

    @functools.cached_property
    def parity_args(self) -> list[jax.Array]:
        """The samples as the arguments of `set_and_step`: qpos, qvel, time, warm, target, action."""
        s = self.samples
        return [jnp.asarray(s[k], jnp.float32) for k in ("qpos", "qvel", "time", "warm", "target",
                                                          "action")]

    @functools.cached_property
    def set_and_step(self):
        """Compiled: states set from [n] physics states, and one vmapped base step from them."""

        def both(qpos, qvel, time, warm, target, action):
            states = jax.vmap(self._from_physics)(qpos, qvel, time, warm, target)
            return states, jax.vmap(self.base.step)(states, action)

        return _compile(both, *self.parity_args)

    @functools.cached_property
    def _parity(self):
        """Our states set from the samples' physics and one vmapped base step from them."""
        return self.set_and_step(*self.parity_args)

    @property
    def states(self):
        """[n] states at the samples' physics (before the step)."""
        return self._parity[0]

    @property
    def stepped(self):
        """[n] states after one base step with the samples' actions."""
        return self._parity[1]

    def draw_ranges(self) -> tuple[np.ndarray, np.ndarray]:
        """The ranges of dm_control's uniform draws in one reset, in order, from its source.

        randomize_limited_and_rotational_joints (walker, reacher): per joint in id order, a
        limited hinge/slide U(range), an unlimited hinge U(-pi, pi); reacher then draws the
        target angle U(0, 2 pi) and radius U(0.05, 0.2); cheetah draws its limited joints.
        """
        model = self.dm.physics.model
        low, high = [], []
        for j in range(model.njnt):
            limited = model.jnt_limited[j] == 1
            if self.domain == "cheetah" and not limited:
                continue
            if limited:
                lo, hi = model.jnt_range[j]
            elif model.jnt_type[j] == 3:  # mjJNT_HINGE
                lo, hi = -np.pi, np.pi
            else:
                continue
            low.append(lo)
            high.append(hi)
        if self.domain == "reacher":
            low += [0.0, 0.05]
            high += [2 * np.pi, 0.20]
        return np.array(low), np.array(high)

    @functools.cache
    def resets(self, n: int, n_ours: int) -> dict:
        """n dm_control resets, the same n replayed by us from their draws, n_ours of our own."""
        dm = suite.load(self.domain, self.task, task_kwargs={"random": 11})
        rs = np.random.RandomState(11)
        low, high = self.draw_ranges()
        dm_draws, dm_obs = [], []
        for _ in range(n):
            dm_draws.append(rs.uniform(low, high))  # what initialize_episode is about to draw
            dm_obs.append(_flat(dm.reset().observation))
        keys = jax.random.split(jax.random.key(3), n_ours)
        ours = jax.jit(jax.vmap(self.base.sample_init))(keys)
        draws = jnp.concatenate([jnp.asarray(np.array(dm_draws), jnp.float32), ours])
        states = _compile(jax.vmap(self.base.reset_with), draws)(draws)
        return {"dm_obs": np.array(dm_obs), "our_draws": np.asarray(ours),
                "replayed": jax.tree.map(lambda x: x[:n], states),
                "ours": jax.tree.map(lambda x: x[n:], states)}


@pytest.fixture(scope="module")
def cases():
    cache: dict[str, Case] = {}

    def get(name: str) -> Case:
        if name not in cache:
            cache[name] = Case(name)
        return cache[name]

    return get


@pytest.mark.parametrize("name", NAMES)
def test_layout_and_timing_match_dm_control(cases, name):
    c = cases(name)
    ts = c.dm.reset()
    spec = c.dm.action_spec()
    assert _flat(ts.observation).shape == (c.obs_size,)
    assert spec.shape == (c.act_size,)
    np.testing.assert_array_equal(spec.minimum, -1.0)
    np.testing.assert_array_equal(spec.maximum, 1.0)
    assert (c.env.observation_size, c.env.action_size) == (c.obs_size, c.act_size)
    assert c.env.action_repeat == c.repeat and c.env.episode_length == 1000 // c.repeat
    # One base step is one dm_control control step; 1000 of them are dm_control's time limit.
    assert c.base.control_timestep == pytest.approx(c.dm.control_timestep())
    assert c.base.mj_model.opt.timestep == c.dm.physics.model.opt.timestep
    assert c.base.n_sub_steps == c.dm._n_sub_steps
    assert c.dm._step_limit == pytest.approx(1000)
    # The MuJoCo settings MJX runs with are dm_control's, untouched.
    for field in ("timestep", "integrator", "solver", "iterations", "tolerance", "ls_iterations",
                  "cone", "disableflags", "enableflags"):
        assert getattr(c.base.mj_model.opt, field) == getattr(c.dm.physics.model.opt, field)
    assert c.base.mjx_model.opt.iterations == c.dm.physics.model.opt.iterations
    assert c.stepped.obs.shape == (c.n, c.obs_size) and c.stepped.obs.dtype == jnp.float32


@pytest.mark.parametrize("name", NAMES)
def test_observation_of_a_set_state_matches(cases, name):
    c = cases(name)
    np.testing.assert_allclose(np.asarray(c.states.obs), c.samples["obs0"], rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("name", NAMES)
def test_one_control_step_matches_dm_control(cases, name):
    c = cases(name)
    obs, reward = np.asarray(c.stepped.obs), np.asarray(c.stepped.reward)
    tol = OBS_TOL[name]
    np.testing.assert_allclose(obs, c.samples["obs1"], rtol=tol, atol=tol)
    if name == "reacher-easy":
        # A step function of the distance: compare exactly away from the 6 cm boundary.
        dist = np.linalg.norm(c.samples["obs1"][:, 2:4], axis=1)
        clear = np.abs(dist - 0.06) > 1e-4
        np.testing.assert_array_equal(reward[clear], c.samples["reward"][clear])
    else:
        np.testing.assert_allclose(reward, c.samples["reward"], rtol=0, atol=REWARD_ATOL)
    # The step did something (no lag, no frozen physics): the observation changed.
    assert np.abs(c.samples["obs1"] - c.samples["obs0"]).max() > 1e-2
    assert not np.asarray(c.stepped.done).any() and not np.asarray(c.stepped.truncated).any()


@pytest.mark.parametrize("name", NAMES)
def test_frames_for_drawing_have_mujocos_lights_and_cameras(cases, name):
    """`replayed` (the video's frames): the lights' and cameras' poses MuJoCo's own forward pass
    computes from the same joint state (MJX leaves the lights at zero: a darker scene)."""
    c = cases(name)
    model, frames = c.base.replayed(c.stepped.data)
    assert len(frames) == len(c.samples["obs1"]) and model.nlight >= 1
    for d in frames:
        ref = mujoco.MjData(model)
        ref.qpos[:], ref.qvel[:] = d.qpos, d.qvel
        mujoco.mj_forward(model, ref)
        for f in ("light_xpos", "light_xdir", "cam_xpos", "cam_xmat"):
            np.testing.assert_allclose(getattr(d, f), getattr(ref, f), rtol=1e-5, atol=1e-5,
                                       err_msg=f)


@pytest.mark.parametrize("name", NAMES)
def test_reward_range_matches_dm_control(cases, name):
    c = cases(name)
    ours, ref = np.asarray(c.stepped.reward), c.samples["reward"]
    assert ours.min() >= 0 and ours.max() <= 1 and ref.min() >= 0 and ref.max() <= 1
    if name == "reacher-easy":
        assert set(np.unique(ref)) == {0.0, 1.0} and set(np.unique(ours)) == {0.0, 1.0}
        np.testing.assert_array_equal(np.asarray(c.stepped.info["success"]), ours > 0)
    else:
        assert ref.max() > 0.05  # the samples exercise the reward, not only its zero
        np.testing.assert_array_equal(np.asarray(c.stepped.info["success"]), 0.0)
    assert ours.max() == pytest.approx(ref.max(), abs=REWARD_ATOL)
    assert ours.min() == pytest.approx(ref.min(), abs=REWARD_ATOL)


@pytest.mark.parametrize("name", [
    "reacher-easy",  # the cheapest to compile; the contact-rich two are slow tests
    pytest.param("walker-walk", marks=pytest.mark.slow),
    pytest.param("cheetah-run", marks=pytest.mark.slow)])
def test_vmap_equals_per_state_steps(cases, name):
    c = cases(name)
    actions = jnp.asarray(c.samples["action"], jnp.float32)
    step = _compile(c.base.step, jax.tree.map(lambda x: x[0], c.states), actions[0])
    for i in range(3):
        one = step(jax.tree.map(lambda x: x[i], c.states), actions[i])
        np.testing.assert_allclose(np.asarray(one.obs), np.asarray(c.stepped.obs[i]),
                                   rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(float(one.reward), float(c.stepped.reward[i]), atol=1e-5)
        np.testing.assert_allclose(np.asarray(one.data.qpos), np.asarray(c.stepped.data.qpos[i]),
                                   rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("name", NAMES)
def test_diverged_physics_ends_the_episode_with_finite_outputs(cases, name):
    c = cases(name)
    assert not np.asarray(c.stepped.info["physics_error"]).any()  # the parity samples are healthy
    # Lane 0 flies off (qvel 1e30: the first control step overflows), lane 1 starts at NaN
    # positions (its observation before the step is partly NaN too); the rest are the samples.
    qpos, qvel, *rest = c.parity_args
    qvel = qvel.at[0].set(1e30)
    qpos = qpos.at[1].set(jnp.nan)
    before, after = c.set_and_step(qpos, qvel, *rest)
    obs, reward = np.asarray(after.obs), np.asarray(after.reward)
    assert np.isfinite(obs).all() and np.isfinite(reward).all()
    for lane in (0, 1):
        assert not np.isfinite(np.asarray(after.data.qvel[lane])).all()  # it did diverge
        assert bool(after.done[lane]) and not bool(after.truncated[lane])
        assert bool(after.info["physics_error"][lane])
        assert not bool(after.info["invalid_action"][lane])
        assert reward[lane] == 0.0 and float(after.info["success"][lane]) == 0.0
        # The last finite observation (the one before the step), zeros where it was not finite.
        prev = np.asarray(before.obs[lane])
        np.testing.assert_array_equal(obs[lane], np.where(np.isfinite(prev), prev, 0.0))
    assert not np.isfinite(np.asarray(before.obs[1])).all()
    # The other lanes are the healthy samples' steps.
    assert not np.asarray(after.info["physics_error"][2:]).any()
    assert not np.asarray(after.done[2:]).any()
    np.testing.assert_allclose(obs[2:], np.asarray(c.stepped.obs[2:]), rtol=1e-6, atol=1e-6)


def _ks_statistic(a: np.ndarray, b: np.ndarray) -> float:
    """Two-sample Kolmogorov-Smirnov distance of 1-d samples."""
    grid = np.sort(np.concatenate([a, b]))
    fa = np.searchsorted(np.sort(a), grid, side="right") / len(a)
    fb = np.searchsorted(np.sort(b), grid, side="right") / len(b)
    return float(np.abs(fa - fb).max())


@pytest.mark.parametrize("name", [  # cheetah-run's reset compiles for a minute: slow
    "walker-walk", "reacher-easy", pytest.param("cheetah-run", marks=pytest.mark.slow)])
def test_reset_replays_dm_control_from_its_draws(cases, name):
    c = cases(name)
    n = SPECS[name][6]
    r = c.resets(n, 0 if name == "cheetah-run" else n)
    # Cheetah's reset runs 200 physics steps (the first with dm_control's stale position stage,
    # see envs/dmc/common.py), so float32 rounding has time to grow (measured ~1e-4).
    tol = OBS_TOL[name]
    np.testing.assert_allclose(np.asarray(r["replayed"].obs), r["dm_obs"], rtol=tol, atol=tol)
    for part in ("replayed", "ours"):
        assert not np.asarray(r[part].done).any()
        np.testing.assert_array_equal(np.asarray(r[part].reward), 0.0)
        np.testing.assert_array_equal(np.asarray(r[part].data.time), 0.0)


@pytest.mark.parametrize("name", NAMES)
def test_sampled_draws_follow_dm_control_ranges(cases, name):
    c = cases(name)
    low, high = c.draw_ranges()
    np.testing.assert_allclose(c.base.init_low, low, rtol=1e-12)
    np.testing.assert_allclose(c.base.init_high, high, rtol=1e-12)
    keys = jax.random.split(jax.random.key(9), 4000)
    u = (np.asarray(jax.jit(jax.vmap(c.base.sample_init))(keys)) - low) / (high - low)
    assert u.min() >= 0 and u.max() <= 1
    crit = 1.95 / np.sqrt(len(u))  # one-sample KS, 0.1% level
    for j in range(u.shape[1]):
        grid = np.sort(u[:, j])
        ks = np.abs(np.arange(1, len(grid) + 1) / len(grid) - grid).max()
        assert ks < crit, (j, ks)
    assert np.abs(np.corrcoef(u.T) - np.eye(u.shape[1])).max() < 0.1  # independent draws


def _check_initial_statistics(c: Case, n: int) -> None:
    r = c.resets(n, n)
    ours, ref = np.asarray(r["ours"].obs, np.float64), r["dm_obs"]
    assert np.isfinite(ours).all() and ours.shape == (n, c.obs_size)
    m1, m2, s1, s2 = ours.mean(0), ref.mean(0), ours.std(0), ref.std(0)
    # Means within 5 standard errors of their difference; stds within 5 of their (normal-theory)
    # relative standard errors; small absolute floors for (near-)constant entries.
    se = np.sqrt((s1**2 + s2**2) / n)
    bad_mean = np.abs(m1 - m2) > 5 * se + 1e-3
    bad_std = np.abs(s1 - s2) > 5 * np.sqrt(1 / n) * np.maximum(s1, s2) + 2e-3
    assert not bad_mean.any(), (np.flatnonzero(bad_mean), m1[bad_mean], m2[bad_mean])
    assert not bad_std.any(), (np.flatnonzero(bad_std), s1[bad_std], s2[bad_std])
    # Whole distributions, entry by entry: KS distance below its 0.1% critical value. Values are
    # rounded to 1e-4 first, so that constants (float32 1.3 vs float64 1.3) compare equal.
    crit = 1.95 * np.sqrt(2 / n)
    ks = [_ks_statistic(np.round(ours[:, j], 4), np.round(ref[:, j], 4))
          for j in range(c.obs_size)]
    assert max(ks) < crit, (int(np.argmax(ks)), max(ks), crit)


@pytest.mark.parametrize("name", [
    "walker-walk", "reacher-easy", pytest.param("cheetah-run", marks=pytest.mark.slow)])
def test_initial_state_statistics_match_dm_control(cases, name):
    _check_initial_statistics(cases(name), 1000 if name != "cheetah-run" else 500)


def test_reacher_target_distribution(cases):
    c = cases("reacher-easy")
    n = SPECS["reacher-easy"][6]
    target = np.asarray(c.resets(n, n)["ours"].data.geom_xpos[:, c.base._target, :2], np.float64)
    radius = np.linalg.norm(target, axis=1)
    angle = np.arctan2(target[:, 0], target[:, 1]) % (2 * np.pi)  # x = r sin a, y = r cos a
    assert radius.min() >= 0.05 - 1e-6 and radius.max() <= 0.20 + 1e-6
    assert abs(radius.mean() - 0.125) < 0.01
    assert np.histogram(angle, bins=4, range=(0, 2 * np.pi))[0].min() > 0.2 * len(angle)
    # The target stays put through a step (dm_control keeps it in the model).
    np.testing.assert_allclose(
        np.asarray(c.stepped.data.geom_xpos[:, c.base._target, :2]), c.samples["target"],
        atol=1e-7)


@pytest.mark.parametrize("name", NAMES)
def test_factory_overrides(name):
    repeat = SPECS[name][4]
    env = envs.make(name, action_repeat=1)
    assert env.action_repeat == 1 and env.episode_length == 1000
    env = envs.make(name, episode_env_steps=40 * repeat, action_repeat=None)
    assert env.action_repeat == repeat and env.episode_length == 40
    with pytest.raises(ValueError) as err:
        envs.make(name, action_repeat=3, episode_env_steps=1000)
    assert "action_repeat=3" in str(err.value) and "episode_env_steps=1000" in str(err.value)
    with pytest.raises(ValueError) as err:
        envs.make(name, frame_skip=2)
    assert "frame_skip" in str(err.value) and "action_repeat" in str(err.value)
    assert "episode_env_steps" in str(err.value)
    for bad in (0, -2, 1.5, True):
        with pytest.raises(ValueError, match="action_repeat"):
            envs.make(name, action_repeat=bad)
