"""Watch a trained agent: deterministic evaluation episodes from a run's newest intact checkpoint.

    python -m experiments.evaluate --out runs/walker [--episodes 10] [--seed 0] [--video walker.mp4]

The episodes are `Trainer.evaluate`'s (the computation behind eval.csv), for every trained seed in
one vmapped program. Seed 0 is the run's own evaluation stream at the checkpoint's iteration: for
a checkpoint taken at an evaluation point, with the config's episode count, it repeats eval.csv's
row of that point; any other `--seed S` folds S into the run key.

`--video` records the first evaluated episode of the first seed (or of `--video-seed`), one frame
per decision: for DMC tasks the states of the evaluation run again by the program that also
returns them (MJX's through `mjx.get_data`), a warning where its rounding lets the episode part
from the evaluated one; for MetaWorld tasks its actions replayed from the same reset on a
separate deterministic host simulator. The returns printed are always the evaluation's own.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np

from experiments import (Parser, check_writable, fail, in_use, inform, int_in, integer, replacing,
                         run_main)

VIDEO_SUFFIXES = (".mp4", ".gif")
FRAME_HEIGHT, FRAME_WIDTH = 240, 320  # dm_control's default render size
METAWORLD_CAMERA = "corner2"  # MetaWorld's corner cameras are rolled by 180 degrees: turned back
# a MetaWorld replay's observations within this of the evaluated ones are the same episode (the
# host simulator is deterministic: float32 observations agree to their rounding)
REPLAY_TOLERANCE = 1e-4


def parse_args(argv=None) -> argparse.Namespace:
    p = Parser(prog="python -m experiments.evaluate", description=__doc__.split("\n")[0])
    p.add_argument("--out", required=True, help="run directory (from experiments.train)")
    p.add_argument("--episodes", type=integer, help="episodes per trained seed (default: the run's "
                                                 "train.eval_episodes)")
    p.add_argument("--seed", type=int_in(0, 2**32 - 1), default=0,
                   help="evaluation randomness (default 0: the run's own evaluation stream)")
    p.add_argument("--video", help="also record one seed's first episode (.mp4 or .gif)")
    p.add_argument("--video-seed", type=integer,
                   help="the seed whose episode --video records (default: the run's first)")
    p.add_argument("--no-compile-cache", action="store_true",
                   help="do not use the persistent compilation cache")
    return p.parse_args(argv)


# ---- checks before anything heavy is imported -------------------------------------------------
def check_video_path(video: Path) -> None:
    """The video path has an accepted suffix, its writer is installed and its folder is writable
    (created if missing)."""
    if video.is_dir():  # first: a folder's name has no file type to name
        raise ValueError(f"invalid --video {video}: it is a directory; give a file path")
    if video.suffix.lower() not in VIDEO_SUFFIXES:
        raise ValueError(f"invalid --video {video}: accepted file types are "
                         f"{', '.join(VIDEO_SUFFIXES)}")
    if video.suffix.lower() == ".mp4":
        try:
            import av  # noqa: F401
        except ImportError:
            raise ValueError("--video .mp4 needs PyAV: pip install -e \".[video]\" (or give a "
                             ".gif path)") from None
    check_writable(video.parent, f"--video {video}")


def _cannot_render(e: Exception) -> str:
    return (f"cannot render the episode ({type(e).__name__}: {e}); rendering needs a working "
            f"MUJOCO_GL backend (egl or osmesa; now {os.environ.get('MUJOCO_GL', 'unset')!r})")


def check_rendering() -> None:
    """MuJoCo can open a renderer under this MUJOCO_GL (an empty model's): else ValueError."""
    import mujoco

    try:
        with mujoco.Renderer(mujoco.MjModel.from_xml_string("<mujoco/>"), 8, 8) as r:
            r.render()
    except Exception as e:  # no GL context (EGL/OSMesa missing, glfw without a display)
        raise ValueError(_cannot_render(e)) from None


# ---- evaluation -------------------------------------------------------------------------------
def _eval_keys(states, seed: int):
    """The run keys that `Trainer.evaluate` folds the evaluation stream from, for --seed."""
    import jax

    if seed == 0:
        return states.key
    return jax.vmap(lambda k: jax.random.fold_in(k, seed))(states.key)


def evaluate_states(trainer, states, iteration: int, seed: int = 0, record: bool = False) -> dict:
    """`Trainer.evaluate` of every seed of `states` ([S]-stacked) after iteration `iteration`,
    with the evaluation randomness of `seed` (the run's own evaluation program; `record` adds
    the first episode's states); host numpy arrays [S, ...]. ValueError naming --episodes when
    the episodes do not fit in the device's memory."""
    import jax
    import jax.numpy as jnp

    states = states.replace(key=_eval_keys(states, seed))
    fn = jax.jit(jax.vmap(lambda st, i: trainer.evaluate(st, i, record), in_axes=(0, None)))
    try:
        return jax.device_get(fn(states, jnp.int32(iteration)))
    except jax.errors.JaxRuntimeError as e:  # the episodes run as one batch
        if "RESOURCE_EXHAUSTED" not in str(e):
            raise
        episodes = trainer.config.train.eval_episodes
        raise ValueError(f"--episodes {episodes}: the episodes of every seed run at once, "
                         f"and {episodes} do not fit in the device's memory (XLA: "
                         f"{str(e).splitlines()[0]}): give fewer") from None


# ---- rendering --------------------------------------------------------------------------------
def _drift_warning(drift, say) -> None:
    """Says from which decision the replay (what the video shows) leaves the evaluated episode;
    `drift` [T] is each decision's largest observation difference."""
    drift = np.asarray(drift, np.float64)
    off = np.flatnonzero(~(drift <= REPLAY_TOLERANCE))  # NaN (a replay whose physics blew up) too
    if off.size:
        say(f"warning: the replayed episode drifted from the evaluated one from decision "
            f"{off[0] + 1} of {drift.size} on (observations differ by up to "
            f"{np.max(drift, initial=0.0, where=~np.isnan(drift)):.3g}"
            f"{', and are NaN at some' if np.isnan(drift).any() else ''}): "
            "the frames from there are not the episode whose return is printed")


def render_dmc(env, data) -> list:
    """Frames [H, W, 3] uint8 of a DMC episode from its env's state data after each decision
    (`data`, leaves [T, ...], as `Trainer.evaluate(..., record=True)` returns it)."""
    import mujoco

    model, host = env.unwrapped.replayed(data)
    camera = 0 if model.ncam > 0 else -1  # dm_control's tracking "side" / reacher's "fixed"
    frames = []
    with mujoco.Renderer(model, FRAME_HEIGHT, FRAME_WIDTH) as renderer:
        for d in host:  # each state as the env's `replayed` gives it
            renderer.update_scene(d, camera=camera)
            frames.append(renderer.render().copy())
    return frames


def render_metaworld(env, reset_key, actions, obs, say) -> list:
    """Frames of a MetaWorld episode, replayed on a fresh host simulator: the reset seed words
    of `reset_key` (as the env's own reset draws them), then `actions` [T, N], each repeated
    action_repeat env steps. Says so when the replay's observations drift from `obs` [T, M]."""
    import jax
    import mujoco

    from envs.metaworld_host import make_simulator, seed_simulator

    base = env.unwrapped
    sim = make_simulator(base.task, base.episode_env_steps)
    seed_simulator(sim, np.asarray(jax.device_get(base._seeds(reset_key))))
    sim.reset()
    frames, drift = [], []
    try:
        with mujoco.Renderer(sim.model, FRAME_HEIGHT, FRAME_WIDTH) as renderer:
            for t, action in enumerate(np.asarray(actions, np.float32)):
                for _ in range(env.action_repeat):
                    o, *_ = sim.step(np.clip(action, -1.0, 1.0))
                drift.append(float(np.max(np.abs(np.asarray(o, np.float32) - obs[t]))))
                renderer.update_scene(sim.data, camera=METAWORLD_CAMERA)
                frames.append(renderer.render()[::-1, ::-1].copy())
    finally:
        sim.close()
    _drift_warning(drift, say)
    return frames


def gif_durations(n: int, fps: float) -> list[int]:
    """Per-frame durations in ms for a GIF, which stores whole centiseconds: each frame ends at
    its true time rounded, so that 40 fps (2.5 cs) alternates 2 and 3 cs instead of playing at
    50; at most 50 fps, as players slow frames under 2 cs down to 10."""
    cs = 100 / min(fps, 50.0)
    return [10 * (round((i + 1) * cs) - round(i * cs)) for i in range(n)]


def write_video(path: Path, frames, fps: float) -> None:
    """Frames [H, W, 3] uint8 as an H.264 .mp4 (PyAV) or a .gif (Pillow), written atomically."""
    with replacing(path) as tmp:
        if path.suffix.lower() == ".gif":
            from PIL import Image

            images = [Image.fromarray(np.asarray(f)) for f in frames]
            images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:],
                           duration=gif_durations(len(images), fps), loop=0)
        else:
            import av
            from fractions import Fraction

            with av.open(str(tmp), "w", format="mp4") as container:
                stream = container.add_stream("libx264", rate=Fraction(fps).limit_denominator(1000))
                stream.height, stream.width = np.asarray(frames[0]).shape[:2]
                stream.pix_fmt = "yuv420p"
                for f in frames:
                    frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")
                    container.mux(stream.encode(frame))
                container.mux(stream.encode())


# ---- the command ------------------------------------------------------------------------------
def main(argv=None) -> int:
    args = parse_args(argv)
    out = Path(args.out).expanduser().absolute()  # orbax refuses relative paths
    video = None if args.video is None else Path(args.video).expanduser().absolute()
    try:
        if args.episodes is not None and args.episodes < 1:
            raise ValueError(f"invalid --episodes={args.episodes}: accepted values are "
                             "integers >= 1")
        from experiments.runlog import read_run_config

        _, config, seeds = read_run_config(out)
        if args.video_seed is not None and video is None:
            raise ValueError("--video-seed chooses the episode of --video: give --video too")
        if args.video_seed is not None and args.video_seed not in seeds:
            raise ValueError(f"invalid --video-seed={args.video_seed}: accepted values are the "
                             f"run's seeds {', '.join(map(str, seeds))}")
        if video is not None:
            check_video_path(video)
            os.environ.setdefault("MUJOCO_GL", "egl")  # headless; read once, at MuJoCo's import
        from qttdm_jax import checkpoint

        if checkpoint.latest_step(out / "checkpoints") is None:
            raise ValueError(f"no checkpoint in {out / 'checkpoints'}: " + (
                "the run is still before its first one (a train holds --out)" if in_use(out)
                else "the run stopped before its first one"))
        if video is not None:
            check_rendering()  # before the evaluation, which takes a while
        import envs

        env = envs.make(config.task, **config.env.overrides())
    except ValueError as e:
        return fail(e)
    try:
        return _evaluate(args, out, config, seeds, env, video)
    finally:
        close = getattr(env.unwrapped, "close", None)  # MetaWorld's simulators and workers
        if close is not None:
            close()


def _evaluate(args, out: Path, config, seeds, env, video: Path | None) -> int:
    import jax

    from experiments.runner import restore_run
    from experiments.train import compile_cache
    from qttdm_jax import bins, checkpoint
    from qttdm_jax.config import METAWORLD_TASKS, override
    from qttdm_jax.train import make_train

    compile_cache(not args.no_compile_cache)
    episodes = args.episodes or config.train.eval_episodes
    try:
        saved_trainer = make_train(config, env)
        trainer = make_train(override(config, ("train.eval_episodes", episodes)), env)

        def say(msg: str) -> None:  # restore_run speaks of resuming: here nothing resumes
            inform(msg.replace("resuming from checkpoint", "loaded checkpoint", 1))

        states, iteration = restore_run(trainer, saved_trainer, seeds, out / "checkpoints", say)
    except checkpoint.CheckpointError as e:
        return fail(e if isinstance(e, checkpoint.CheckpointRefused) else
                    f"no intact checkpoint: {e}")
    except ValueError as e:
        return fail(e)
    if iteration < 1:
        return fail(f"the checkpoint in {out / 'checkpoints'} holds no finished iteration")
    s = trainer.schedule
    i = iteration - 1  # the last iteration done
    mw = config.task in METAWORLD_TASKS
    print(f"{config.task} / {config.agent.kind}: {episodes} evaluation episode(s) per seed after "
          f"{iteration} iteration(s) ({iteration * s.env_steps_per_iteration} env steps), "
          f"evaluation seed {args.seed}")

    # the printed numbers are always the program behind eval.csv's: the one that also returns
    # the states a DMC video draws is another compile, whose rounding may part from it
    try:
        ev = evaluate_states(trainer, states, i, args.seed)
    except ValueError as e:
        return fail(e)
    for si, seed in enumerate(seeds):
        line = (f"seed {seed}: return {float(ev['eval_return_mean'][si]):.3f} +- "
                f"{float(ev['eval_return_std'][si]):.3f}")
        if mw:
            line += f", success {100 * float(ev['eval_success'][si]):.1f}%"
        print(line, flush=True)
    if video is None:
        return 0
    # the video: the first evaluation episode of seed `shown`; `evaluated` is its return as the
    # printed numbers' program computed it, `drawn` as the recording program did
    shown = seeds[0] if args.video_seed is None else args.video_seed
    si = seeds.index(shown)
    evaluated = float(ev["eval_returns"][si][0])
    if not mw:  # MetaWorld replays on the host; DMC draws the states of the shown seed alone
        states, si = jax.tree.map(lambda x: x[si:si + 1], states), 0
        try:
            ev = evaluate_states(trainer, states, i, args.seed, record=True)
        except ValueError as e:
            return fail(e)
    try:
        if mw:
            k_reset = trainer.evaluation_reset_key(_eval_keys(states, args.seed)[si], i)
            actions = np.asarray(bins.from_bins(ev["eval_first_actions"][si],
                                                config.agent.num_bins))
            frames = render_metaworld(env, k_reset, actions, ev["eval_first_obs"][si][1:], inform)
        else:
            frames = render_dmc(env, jax.tree.map(lambda x: x[si], ev["eval_first_data"]))
    except Exception as e:  # the renderer failed on the episode's own model
        return fail(_cannot_render(e))
    fps = 1.0 / (env.unwrapped.control_timestep * env.action_repeat)
    try:
        write_video(video, frames, fps)
    except OSError as e:
        return fail(f"cannot write --video {video}: {e.strerror or e}")
    drawn = float(ev["eval_returns"][si][0])
    line = (f"video: seed {shown}, episode 0, return {drawn:.3f}, "
            f"{len(frames)} frames (one per decision) at {fps:.3g} fps -> {video}")
    if mw:
        line += f" (success at the end: {bool(ev['eval_successes'][si][0] > 0)})"
    print(line)
    parted_warning(drawn, evaluated, inform)
    return 0


def parted_warning(drawn: float, evaluated: float, say) -> None:
    """Says so when the video's episode (return `drawn`) is not the evaluated episode 0 whose
    return the printed numbers hold (`evaluated`, to the 3 decimals printed)."""
    if not abs(drawn - evaluated) < 5e-4:  # NaN too
        say(f"warning: the video's episode returned {drawn:.3f} where the evaluated episode 0 "
            f"returned {evaluated:.3f}: the program that keeps the states to draw rounds "
            "differently, and the episode parted from the evaluated one (the numbers above "
            "are the evaluation's, as in eval.csv)")


if __name__ == "__main__":
    run_main(main)
