"""Host side of the MetaWorld tasks: a bounded pool of real MetaWorld simulators ("lanes").

A lane is one `<task>-v3-goal-observable` simulator, reset from two uint32 seed words (the same
words give the same episode in any lane). Jitted code holds only a receipt `(lane, gen, t)`,
checked at every call, so a copied, replayed or stale State raises a `MetaWorldError` instead of
stepping someone else's episode. Nothing here may call JAX: it runs inside host callbacks (where
calling JAX deadlocks) and in worker processes (`envs/metaworld_shards.py`).
"""

from __future__ import annotations

import functools
import itertools
import threading
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from envs.metaworld_shards import ShardError, Shards, describe
from envs.registry import METAWORLD_ACTION_SIZE as ACTION_SIZE
from envs.registry import METAWORLD_OBS_SIZE as OBS_SIZE
_MAX_GEN = 2**31 - 1
# MuJoCo C resets a simulation whose state went bad (NaN, inf or beyond 1e10) and counts a warning.
_BAD_STATE = (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
              mujoco.mjtWarning.mjWARN_BADQACC)


class MetaWorldError(RuntimeError):
    """A MetaWorld lane could not do what was asked (simulator exception or an invalid receipt)."""


def make_simulator(task: str, max_path_length: int):
    """One real MetaWorld environment for `task` (e.g. "hammer"), goals randomised at each reset."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

    cls = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{task}-v3-goal-observable"]
    # seed=0 makes the constructor's own reset leave the global numpy RNG untouched.
    env = cls(seed=0)
    env._freeze_rand_vec = False
    env.seeded_rand_vec = True  # goals from env.np_random (re-seeded per episode), not np.random
    env.max_path_length = max_path_length
    return env


def seed_simulator(env, seed_words) -> None:
    """Make the next `env.reset()` a deterministic function of two uint32 words."""
    words = [int(w) for w in np.asarray(seed_words, np.uint32).reshape(2)]
    env.np_random = np.random.Generator(np.random.PCG64(np.random.SeedSequence(words)))


def _bad_state_count(env) -> int:
    return sum(int(env.data.warning[w].number) for w in _BAD_STATE)


class _Simulators:
    """The simulators of some lanes, in the process where it lives. Errors are returned, not
    raised (as (row, text) pairs), so that the pool can name the lane."""

    def __init__(self, task: str, max_path_length: int):
        self.task = task
        self.max_path_length = max_path_length
        self.envs: dict[int, Any] = {}

    def _env(self, lane: int):
        env = self.envs.get(lane)
        if env is None:
            env = self.envs[lane] = make_simulator(self.task, self.max_path_length)
        return env

    def reset(self, lanes, seeds):
        obs = np.zeros((len(lanes), OBS_SIZE), np.float32)
        errors = []
        for i, lane in enumerate(lanes):
            try:
                env = self._env(int(lane))
                seed_simulator(env, seeds[i])
                obs[i] = env.reset()[0]
            except Exception as exc:  # reported with the lane by the pool
                errors.append((i, describe(exc)))
        return obs, errors

    def step(self, lanes, actions, repeat):
        n = len(lanes)
        obs = np.zeros((n, OBS_SIZE), np.float32)
        reward, success, diverged = np.zeros((3, n), np.float32)
        errors = []
        for i, lane in enumerate(lanes):
            try:
                env = self.envs[int(lane)]
                bad, time = _bad_state_count(env), float(env.data.time)
                total = 0.0
                for _ in range(repeat):
                    o, r, _, _, info = env.step(actions[i])
                    total += float(r)
                obs[i] = o
                reward[i] = total
                success[i] = float(info["success"])
                # MuJoCo's own reset of a diverged state: a new warning, or time went back.
                diverged[i] = _bad_state_count(env) != bad or float(env.data.time) < time
            except Exception as exc:
                errors.append((i, describe(exc)))
        return (obs, reward, success, diverged), errors

    def close(self) -> None:
        self.envs.clear()


@dataclass
class _Lane:
    shard: int
    gen: int = 0  # 0: never handed out
    t: int = 0  # env steps taken in the current episode
    alive: bool = False  # reset succeeded and nothing failed since
    last_use: int = 0
    ended: str = ""  # how the previous generation ended (for the stale-receipt message)
    failure: str = ""  # why the current generation is not alive


class LanePool:
    """The lanes of one Env object. All arrays are batched over lanes: `[B]`, `[B, 2]`, `[B, 39]`.

    task: MetaWorld task name without version ("hammer"); max_path_length: env steps per episode
    (MetaWorld raises when a lane is stepped past it); max_lanes: most simulators kept (a reset of
    more lanes at once creates as many); workers: shards stepped in parallel, all but the first
    in worker processes (1: all in the calling thread; `envs/metaworld_shards.py`).

    A failed host call (MetaWorld raised, a receipt was invalid, a worker died) raises, and every
    lane of that batch then needs a reset (stepping it says why); `reset` takes them first.
    """

    def __init__(self, task: str, max_path_length: int, max_lanes: int, workers: int):
        self.task = task
        self.name = f"mw-{task}"
        self.max_path_length = max_path_length
        self.max_lanes = max_lanes
        self.workers = workers
        self._lock = threading.Lock()
        self._clock = itertools.count(1)
        self._lanes: list[_Lane] = []
        self._shards: Shards | None = None  # started on first use
        self.last_error: MetaWorldError | None = None

    # ---- shards -------------------------------------------------------------------------------
    def _start(self) -> Shards:
        if self._shards is None:
            factory = functools.partial(_Simulators, self.task, self.max_path_length)
            self._shards = Shards(factory, self.workers, self.name)
        return self._shards

    def close(self) -> None:
        """Stops worker processes and frees every simulator; the pool restarts empty if used."""
        with self._lock:
            if self._shards is not None:
                self._shards.close()
                self._shards = None
            self._lanes = []

    def _execute(self, op: str, lanes: np.ndarray, shard_args, what: str) -> list:
        """Runs `op` on `lanes`, every shard's part at once -> [(rows, result)] per shard.

        `shard_args(lanes, rows)` builds one shard's arguments from its lanes and their rows.
        Raises on any failure. The jitted caller then gets no State back, so no lane of the batch
        can go on: all of them are left needing a reset (failed ones say why).
        """
        shards = self._start()
        owner = np.array([self._lanes[i].shard for i in lanes], np.int64)
        groups = [(k, np.nonzero(owner == k)[0]) for k in range(len(shards))]
        groups = [(k, rows) for k, rows in groups if rows.size]
        try:
            results = shards.run(op, [(k, shard_args(lanes[rows], rows)) for k, rows in groups])
        except ShardError as exc:
            for k in shards.replace_dead():
                for lane in self._lanes:
                    if lane.shard == k:
                        lane.alive = False
                        lane.failure = f"its worker process {k} died"
            self._abandon(lanes, f"another part of its batch failed in {what}")
            self._fail(str(exc))
        results = [(rows, result) for (_, rows), result in zip(groups, results)]
        errors = [(int(rows[i]), text) for rows, (_, errs) in results for i, text in errs]
        if not errors:
            return results
        i, text = min(errors)
        rec = self._lanes[lanes[i]]
        more = f" ({len(errors) - 1} more lanes of the batch failed too)" if len(errors) > 1 else ""
        msg = (f"MetaWorld {self.task}-v3 raised in {what} of lane {lanes[i]} (generation "
               f"{rec.gen}, at env step {rec.t} of {self.max_path_length}){more}: {text}")
        for j, _ in errors:
            self._lanes[lanes[j]].alive = False
            self._lanes[lanes[j]].failure = f"MetaWorld raised in its {what}"
        self._abandon(lanes, f"another lane of its batch failed in {what}")
        self._fail(msg)

    # ---- receipts -----------------------------------------------------------------------------
    def _fail(self, msg: str):
        self.last_error = MetaWorldError(f"{self.name}: {msg}")
        raise self.last_error from None  # from the ShardError in `_execute`: its text is in msg

    def _check(self, lanes, gens, ts, what: str) -> np.ndarray:
        """Validates receipts (ts=None: any t) and returns the lanes as int64 [B]."""
        lanes = np.asarray(lanes, np.int64).reshape(-1)
        # Plain Python on lists: batches are small and this runs on every host call.
        lane_l = lanes.tolist()
        gen_l = np.asarray(gens).reshape(-1).tolist()
        recs = self._lanes
        for lane, gen in zip(lane_l, gen_l):
            if lane < 0 or lane >= len(recs) or recs[lane].gen == 0 or gen == 0:
                self._fail(f"lane {lane} was never reset: {what} needs a State that comes from "
                           "this env's reset")
        if len(set(lane_l)) != len(lane_l):
            dup = max(set(lane_l), key=lane_l.count)
            self._fail(f"lane {dup} appears {lane_l.count(dup)} times in one {what} batch: the "
                       "State was duplicated (e.g. vmap over an unbatched State); a host simulator "
                       "cannot be copied")
        t_l = None if ts is None else np.asarray(ts).reshape(-1).tolist()
        for j, (lane, gen) in enumerate(zip(lane_l, gen_l)):
            rec = recs[lane]
            if gen != rec.gen:
                self._fail(f"lane {lane} is stale in {what}: its episode (generation {gen}) is "
                           f"gone, {rec.ended or 'the lane was reset since'} (now generation "
                           f"{rec.gen})")
            if t_l is None:
                continue
            if not rec.alive:
                self._fail(f"lane {lane} cannot {what}: {rec.failure}; reset it first")
            if t_l[j] != rec.t:
                self._fail(f"lane {lane} is at env step {rec.t} of its episode but the State says "
                           f"{t_l[j]}: the State was reused or replayed in {what}; a host "
                           "simulator cannot branch or rewind")
        return lanes

    def _abandon(self, lanes, why: str) -> None:
        for i in lanes:
            rec = self._lanes[i]
            if rec.alive:
                rec.alive = False
                rec.failure = why

    # ---- allocation ---------------------------------------------------------------------------
    def _allocate(self, n: int) -> np.ndarray:
        """Lanes for a reset of `n`: failed lanes first, then lanes whose episode is over (t at
        `max_path_length`; AutoReset resets such a lane in place within the same jitted step), new
        lanes while fewer than `max_lanes` exist (or `n`: a batch's episodes all run at once, so
        16 vmapped seeds evaluating 10 episodes each get their 160 lanes), and last the least
        recently used live lanes (their holders then get the stale-receipt error). So two
        programs sharing one Env get disjoint lanes, and repeated evaluations reuse the previous
        one's finished lanes."""
        taken: list[int] = []
        load = np.zeros(self.workers, np.int64)

        def pick(candidates, ended):
            # Spread one batch over the shards, so that every shard steps its part in parallel.
            candidates = [i for i in candidates if i not in taken]
            while len(taken) < n and candidates:
                best = min(candidates, key=lambda i: (load[self._lanes[i].shard], i))
                candidates.remove(best)
                taken.append(best)
                load[self._lanes[best].shard] += 1
                self._lanes[best].ended = ended

        lanes = self._lanes
        pick([i for i, l in enumerate(lanes) if not l.alive],
             "its lane failed and another reset took it")
        pick([i for i, l in enumerate(lanes) if l.t >= self.max_path_length],
             "its episode was over and another reset took the lane")
        while len(taken) < n and len(lanes) < max(self.max_lanes, n):
            lanes.append(_Lane(shard=int(np.argmin(load))))
            pick([len(lanes) - 1], "")
        rest = sorted((i for i in range(len(lanes)) if i not in taken),
                      key=lambda i: lanes[i].last_use)
        for i in rest[: n - len(taken)]:
            taken.append(i)
            lanes[i].ended = (f"recycled by another reset because more than max_lanes="
                              f"{self.max_lanes} lanes were in use")
        return np.array(taken, np.int64)

    def _reset_lanes(self, lanes: np.ndarray, seeds: np.ndarray, what: str):
        """Starts a new generation in `lanes` -> (obs [B, 39] float32, gens [B] int32)."""
        stamp = next(self._clock)
        for i in lanes:
            rec = self._lanes[i]
            rec.gen = rec.gen % _MAX_GEN + 1
            rec.t = 0
            rec.alive = True
            rec.failure = ""
            rec.last_use = stamp
        obs = np.zeros((len(lanes), OBS_SIZE), np.float32)
        args = lambda idx, rows: (idx, seeds[rows])  # noqa: E731
        for rows, (o, _) in self._execute("reset", lanes, args, what):
            obs[rows] = o
        return obs, np.array([self._lanes[i].gen for i in lanes], np.int32)

    # ---- the three host calls -----------------------------------------------------------------
    def reset(self, seeds):
        """seeds [B, 2] uint32 -> (lanes [B] int32, gens [B] int32, obs [B, 39] float32)."""
        with self._lock:
            seeds = np.array(seeds, np.uint32).reshape(-1, 2)
            lanes = self._allocate(len(seeds))
            obs, gens = self._reset_lanes(lanes, seeds, "reset")
            return lanes.astype(np.int32), gens, obs

    def step(self, lanes, gens, ts, actions, repeat: int):
        """Steps each lane `repeat` env steps with its action [B, 4]; ts [B]: the State's env steps.

        Returns obs [B, 39] float32 after the last step, reward [B] float32 summed over the
        repeat, success [B] float32 of the last step, diverged [B] float32 (1: MuJoCo found the
        state bad during the decision and reset the simulation by itself).
        """
        with self._lock:
            lanes = self._check(lanes, gens, ts, "step")
            actions = np.array(actions, np.float32).reshape(-1, ACTION_SIZE)
            n = len(lanes)
            obs = np.zeros((n, OBS_SIZE), np.float32)
            reward, success, diverged = np.zeros((3, n), np.float32)
            args = lambda idx, rows: (idx, actions[rows], repeat)  # noqa: E731
            for rows, ((o, r, s, d), _) in self._execute("step", lanes, args, "step"):
                obs[rows], reward[rows], success[rows], diverged[rows] = o, r, s, d
            stamp = next(self._clock)
            for i in lanes.tolist():
                rec = self._lanes[i]
                rec.t += repeat
                rec.last_use = stamp
            return obs, reward, success, diverged

    def masked_reset(self, lanes, gens, done, seeds):
        """Starts a new episode in the lanes where `done` [B] bool; the others are untouched.

        Returns obs [B, 39] float32 (zeros where not done) and the lanes' gens [B] int32.
        """
        with self._lock:
            done = np.asarray(done, bool).reshape(-1)
            lanes = np.asarray(lanes, np.int64).reshape(-1)
            gens_out = np.array(gens, np.int32).reshape(-1)
            obs = np.zeros((len(lanes), OBS_SIZE), np.float32)
            rows = np.nonzero(done)[0]
            if rows.size:
                # Any t: the step that ended the episode may even have failed; a reset repairs it.
                sel = self._check(lanes[rows], gens_out[rows], None, "masked_reset")
                for i in sel:
                    self._lanes[i].ended = "masked_reset started a new episode in the lane"
                seeds = np.array(seeds, np.uint32).reshape(-1, 2)[rows]
                obs[rows], gens_out[rows] = self._reset_lanes(sel, seeds, "masked_reset")
            return obs, gens_out

    # ---- introspection (tests, benchmarks) ----------------------------------------------------
    @property
    def num_lanes(self) -> int:
        """Simulators created so far (never more than max_lanes)."""
        return len(self._lanes)


# ---- the packed layout of the host calls ------------------------------------------------------
# Each host call takes ONE int32 array and returns ONE array (a host call pays per argument), so
# lanes, receipts, actions and seeds travel together, floats bit-cast.
# step:         in  [B, 7]  int32: lane, gen, t, action (4 x float32 bits)
#               out [B, 42] float32: obs (39), reward, success, diverged
# reset:        in  [B, 2]  int32: seed words (uint32 bits)
#               out [B, 41] int32: lane, gen, obs (39 x float32 bits)
# masked_reset: in  [B, 5]  int32: lane, gen, done, seed words
#               out [B, 40] int32: gen, obs (39 x float32 bits)
STEP_IN, STEP_OUT = 3 + ACTION_SIZE, OBS_SIZE + 3
RESET_IN, RESET_OUT = 2, 2 + OBS_SIZE
MASKED_IN, MASKED_OUT = 5, 1 + OBS_SIZE


def packed_step(pool: LanePool, repeat: int, packed) -> np.ndarray:
    packed = np.asarray(packed)
    actions = np.ascontiguousarray(packed[:, 3:]).view(np.float32)
    obs, reward, success, diverged = pool.step(packed[:, 0], packed[:, 1], packed[:, 2], actions,
                                               repeat)
    return np.concatenate([obs, reward[:, None], success[:, None], diverged[:, None]], axis=1)


def packed_reset(pool: LanePool, packed) -> np.ndarray:
    lanes, gens, obs = pool.reset(np.asarray(packed).view(np.uint32))
    return np.concatenate([lanes[:, None], gens[:, None], obs.view(np.int32)], axis=1)


def packed_masked_reset(pool: LanePool, packed) -> np.ndarray:
    packed = np.asarray(packed)
    seeds = np.ascontiguousarray(packed[:, 3:]).view(np.uint32)
    obs, gens = pool.masked_reset(packed[:, 0], packed[:, 1], packed[:, 2] != 0, seeds)
    return np.concatenate([gens[:, None], obs.view(np.int32)], axis=1)
