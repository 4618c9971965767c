"""checkpoint.py: bitwise round trips of a realistic run state, retention, crash safety (a real
SIGKILL of a writer mid-save), the fallback past a damaged newest checkpoint, and clear errors for
damaged checkpoints and wrong templates."""

import json
import os
import pathlib
import signal
import subprocess
import sys
import textwrap
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import struct

from qttdm_jax import checkpoint as ckpt
from qttdm_jax import replay
from helpers import subprocess_env


@struct.dataclass
class Agent:
    params: dict
    opt_state: optax.OptState
    target: dict
    step: jax.Array
    name: str = struct.field(pytree_node=False, default="agent")


def run_state(seed=0, num_seeds=2):
    """A run state like train.py's: params, adam state, EMA target, replay buffer, raw keys,
    counters, with a leading seed axis on the agent part."""
    rng = np.random.default_rng(seed)
    params = {
        "dense": {"w": jnp.asarray(rng.normal(size=(num_seeds, 5, 3)), jnp.float32),
                  "b": jnp.asarray(rng.normal(size=(num_seeds, 3)), jnp.bfloat16)},
        "emb": jnp.asarray(rng.normal(size=(num_seeds, 4, 2)), jnp.float16),
    }
    opt = optax.adam(1e-3, eps=1e-4)  # optax refuses eps below float16's smallest normal
    opt_state = jax.vmap(opt.init)(params)
    # one real update, so mu/nu/count are not zeros
    grads = jax.tree.map(lambda p: jnp.ones_like(p) * 0.1, params)
    _, opt_state = jax.vmap(opt.update)(grads, opt_state, params)
    # NaN payloads and -0.0 must survive bit for bit
    special = np.array([np.nan, -0.0, np.inf, -np.inf, 1e-45], np.float32)
    special = special.view(np.uint32)
    special[0] = 0x7FC00123  # a NaN with a payload
    buf = replay.init(3, 4, 2, 2, num_bins=256)
    buf = replay.add(buf, rng.normal(size=(5, 2)), rng.integers(0, 256, (4, 2)),
                     rng.normal(size=4))
    return {
        "agent": Agent(params=params, opt_state=opt_state,
                       target=jax.tree.map(lambda p: p * 0.5, params),
                       step=jnp.array([7, 9], jnp.int32)),
        "buffer": buf,
        "key": jax.random.PRNGKey(seed),
        "planner_mean": jnp.zeros((num_seeds, 3, 2)),
        "flags": jnp.array([True, False]),
        "small_ints": jnp.arange(6, dtype=jnp.int8).reshape(2, 3),
        "special": jnp.asarray(special.view(np.float32)),
    }


def bits(x):
    a = np.asarray(x)
    return a.dtype.str, a.shape, a.tobytes()


def assert_bitwise_equal(a, b):
    la, ta = jax.tree_util.tree_flatten(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    assert ta == tb
    for x, y in zip(la, lb):
        assert str(getattr(x, "dtype", "")) == str(getattr(y, "dtype", ""))
        assert bits(x) == bits(y)


# ----------------------------------------------------------------------------- round trip

def test_round_trip_bitwise(tmp_path):
    state = run_state()
    meta = {"config": {"task": "walker-walk", "horizon": 3}, "env_steps": 12_000, "version": 1}
    path = ckpt.save(tmp_path, 5, state, meta)
    assert path == tmp_path / "5" and path.is_dir()
    template = run_state(seed=1)  # same structure, other values
    restored, got_meta = ckpt.restore(tmp_path, template)
    assert got_meta == meta
    assert_bitwise_equal(restored, state)
    assert restored["agent"].name == "agent"
    # restored arrays live where the template's do
    leaf = restored["agent"].params["dense"]["w"]
    assert isinstance(leaf, jax.Array) and leaf.sharding == template["agent"].params["dense"][
        "w"].sharding


def test_a_seed_sharded_state_restores_onto_the_templates_devices(tmp_path):
    """On 2 CPU devices (a subprocess: the device count is fixed at JAX's start), a state whose
    seed axis is split over both restores with the template's sharding, each device holding its
    own seeds' values; into a one-device template, whole on that device."""
    code = textwrap.dedent(f"""
        import jax, jax.numpy as jnp, numpy as np
        from qttdm_jax import checkpoint as ckpt, sharding
        assert jax.device_count() == 2
        mesh = sharding.seed_mesh(4)
        assert mesh.devices.size == 2
        def state(v):
            return {{"w": jnp.arange(4 * 5 * 3, dtype=jnp.float32).reshape(4, 5, 3) * v,
                     "step": jnp.arange(4, dtype=jnp.int32) * int(v)}}
        saved = sharding.shard_seeds(state(3.0), mesh)
        ckpt.save({str(tmp_path)!r}, 1, saved, {{}})
        template = sharding.shard_seeds(state(0.0), mesh)
        got, _ = ckpt.restore({str(tmp_path)!r}, template)
        for name in ("w", "step"):
            leaf, want = got[name], np.asarray(state(3.0)[name])
            assert leaf.sharding == template[name].sharding, (name, leaf.sharding)
            shards = sorted(leaf.addressable_shards, key=lambda s: s.device.id)
            assert [s.device for s in shards] == list(jax.devices())
            for shard in shards:
                np.testing.assert_array_equal(np.asarray(shard.data), want[shard.index])
                assert shard.data.shape[0] == 2
        one = jax.device_put(state(0.0), jax.devices()[1])
        got, _ = ckpt.restore({str(tmp_path)!r}, one)
        assert got["w"].devices() == {{jax.devices()[1]}}
        np.testing.assert_array_equal(np.asarray(got["w"]), np.asarray(state(3.0)["w"]))
        print("restored")
    """)
    flags = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    env = subprocess_env(XLA_FLAGS=flags.strip(), JAX_PLATFORMS="cpu")
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0 and "restored" in res.stdout, res.stderr[-3000:]


def test_restore_into_abstract_template(tmp_path):
    state = run_state()
    ckpt.save(tmp_path, 1, state, {})
    abstract = jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype), state)
    restored, _ = ckpt.restore(tmp_path, abstract)
    assert_bitwise_equal(restored, state)


def test_template_chosen_from_each_checkpoints_metadata(tmp_path):
    """A callable template gets the checkpoint's metadata: checkpoints of other shapes in one
    directory (a buffer grown between them) each restore, and the newest's shapes win."""
    small, large = run_state(num_seeds=2), run_state(seed=3, num_seeds=3)
    ckpt.save(tmp_path, 1, small, {"seeds": 2})
    ckpt.save(tmp_path, 2, large, {"seeds": 3})
    shapes = {n: jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype), x)
              for n, x in ((2, small), (3, large))}
    seen = []

    def template(metadata):
        seen.append(metadata)
        return shapes[metadata["seeds"]]

    assert_bitwise_equal(ckpt.restore(tmp_path, template, step=1)[0], small)
    assert_bitwise_equal(ckpt.restore_newest(tmp_path, template).state, large)
    assert seen == [{"seeds": 2}, {"seeds": 3}]


def test_resave_same_step_replaces_it_and_later_ones(tmp_path):
    ckpt.save(tmp_path, 3, {"x": jnp.zeros(3)}, {"n": 1})
    ckpt.save(tmp_path, 3, {"x": jnp.ones(3)}, {"n": 2})
    state, meta = ckpt.restore(tmp_path, {"x": jnp.zeros(3)})
    assert meta == {"n": 2} and np.all(np.asarray(state["x"]) == 1)
    assert ckpt.all_steps(tmp_path) == [3]
    ckpt.save(tmp_path, 9, {"x": jnp.ones(3)}, {"n": 9}, keep=5)
    ckpt.save(tmp_path, 5, {"x": jnp.ones(3)}, {"n": 5}, keep=5)  # a run resumed from 3
    assert ckpt.all_steps(tmp_path) == [3, 5]


# ----------------------------------------------------------------------------- retention

def test_keep_last_n_and_latest_step(tmp_path):
    assert ckpt.latest_step(tmp_path / "nothing") is None
    assert not (tmp_path / "nothing").exists()
    assert ckpt.latest_step(tmp_path) is None
    s = {"x": jnp.arange(3)}
    for step in range(5):
        ckpt.save(tmp_path, step * 10, s, {"step": step * 10})  # default keep=2
    assert ckpt.all_steps(tmp_path) == [30, 40]
    assert ckpt.latest_step(tmp_path) == 40
    ckpt.save(tmp_path, 50, s, {}, keep=3)
    assert ckpt.all_steps(tmp_path) == [30, 40, 50]
    ckpt.save(tmp_path, 60, s, {}, keep=1)
    assert ckpt.all_steps(tmp_path) == [60]
    _, meta = ckpt.restore(tmp_path, s, step=60)
    assert meta == {}


@pytest.mark.parametrize("state", [{"s": "text"}, {"e": jnp.zeros((0, 4))}, {"f": 1.5}])
def test_save_rejects_leaves_a_run_never_holds(tmp_path, state):
    with pytest.raises(ValueError, match="invalid state leaf"):
        ckpt.save(tmp_path, 1, state, {})
    assert ckpt.latest_step(tmp_path) is None


def test_a_bad_save_touches_no_saved_checkpoint(tmp_path):
    """Metadata orbax cannot write failed in its writer thread after the later checkpoints had
    been deleted; a typed PRNG key failed inside numpy."""
    good = {"x": jnp.arange(4.0)}
    ckpt.save(tmp_path, 4, good, {"ok": True})
    ckpt.save(tmp_path, 8, good, {"ok": True})
    with pytest.raises(ValueError, match="invalid checkpoint metadata: accepted values are JSON"):
        ckpt.save(tmp_path, 2, good, {"n": object()})
    with pytest.raises(ValueError, match="jax.random.key_data"):
        ckpt.save(tmp_path, 2, {"key": jax.random.key(0)}, {})
    assert ckpt.all_steps(tmp_path) == [4, 8]


# ----------------------------------------------------------------------------- crash safety

def test_partial_leftovers_are_ignored(tmp_path):
    good = {"x": jnp.arange(4.0)}
    ckpt.save(tmp_path, 1, good, {"ok": True})
    # what a crash leaves: orbax's temporary directory of an unfinished save
    tmp = tmp_path / "2.orbax-checkpoint-tmp-1234"
    (tmp / "state").mkdir(parents=True)
    (tmp / "state" / "partial").write_bytes(b"\0" * 10)
    assert ckpt.latest_step(tmp_path) == 1
    state, meta = ckpt.restore(tmp_path, good)
    assert meta == {"ok": True} and bits(state["x"]) == bits(good["x"])



def test_the_next_save_deletes_what_an_interrupted_save_left(tmp_path):
    """A run killed inside the save of step 8 (not a checkpoint_every step) resumes from step
    5 and never saves step 8 again: its temporary folder, as large as a checkpoint, stayed."""
    good = {"x": jnp.arange(4.0)}
    ckpt.save(tmp_path, 5, good, {"ok": True})
    tmp = tmp_path / "8.orbax-checkpoint-tmp-1234"
    (tmp / "state").mkdir(parents=True)
    (tmp / "state" / "partial").write_bytes(b"\0" * 10)
    ckpt.restore(tmp_path, good)  # a read leaves it
    assert tmp.is_dir()
    ckpt.save(tmp_path, 10, good, {"ok": True})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["10", "5"]


CHILD = textwrap.dedent("""
    import sys, time
    import jax, jax.numpy as jnp, numpy as np
    from qttdm_jax import checkpoint
    directory, n = sys.argv[1], int(sys.argv[2])
    step = 0
    while True:
        state = {"big": np.arange(n, dtype=np.float32) + step,
                 "key": jax.random.PRNGKey(step), "step": jnp.int32(step)}
        print("start", step, flush=True)
        t = time.perf_counter()
        checkpoint.save(directory, step, state, {"step": step}, keep=2)
        print("done", step, time.perf_counter() - t, flush=True)
        step += 1
""")


def expected_state(step, n):
    return {"big": np.arange(n, dtype=np.float32) + step, "key": jax.random.PRNGKey(step),
            "step": jnp.int32(step)}


def kill_writer_mid_save(directory: pathlib.Path, n: int, fraction: float) -> bool:
    """Run a writer that saves forever; once two saves are complete, SIGKILL it `fraction` of
    the last save's duration into the third. Returns whether the kill landed before that save
    returned (judged from the writer's own output, not from the files)."""
    script = directory.parent / "child.py"
    script.write_text(CHILD)
    env = dict(os.environ, PYTHONPATH=str(pathlib.Path(__file__).resolve().parents[1]),
               JAX_PLATFORMS="cpu")
    proc = subprocess.Popen([sys.executable, str(script), str(directory), str(n)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        duration = None
        for line in proc.stdout:
            word, step, *rest = line.split()
            if word == "done":
                duration = float(rest[0])
            elif word == "start" and int(step) == 2:
                time.sleep(fraction * duration)
                os.kill(proc.pid, signal.SIGKILL)
                break
        else:
            raise AssertionError(proc.stderr.read()[-2000:])
        tail = proc.stdout.read()
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    return "done 2" not in tail


def check_every_checkpoint_restores(directory, n):
    steps = ckpt.all_steps(directory)
    assert steps and ckpt.latest_step(directory) == steps[-1]
    for step in steps:
        state, meta = ckpt.restore(directory, expected_state(0, n), step=step)
        assert meta == {"step": step}
        assert_bitwise_equal(state, expected_state(step, n))


def test_sigkill_mid_save_never_leaves_a_bad_checkpoint(tmp_path):
    n = 8_000_000  # 32 MB: a save lasts long enough to be interrupted in its middle
    landed = 0
    for attempt, fraction in enumerate((0.3, 0.6, 0.1)):
        directory = tmp_path / f"run{attempt}"
        landed += kill_writer_mid_save(directory, n, fraction)
        check_every_checkpoint_restores(directory, n)
        assert ckpt.latest_step(directory) in (1, 2)
        if landed:
            break
    assert landed, "no kill landed inside a save"
    # the next save works beside the leftovers
    ckpt.save(directory, 1000, expected_state(1000, n), {"step": 1000})
    check_every_checkpoint_restores(directory, n)


@pytest.mark.slow
def test_sigkill_at_many_points(tmp_path):
    n = 8_000_000
    for attempt, fraction in enumerate(np.linspace(0.0, 1.2, 13)):
        directory = tmp_path / f"run{attempt}"
        kill_writer_mid_save(directory, n, fraction)
        check_every_checkpoint_restores(directory, n)


# ----------------------------------------------------------------------------- errors

def data_files(path):
    return sorted((p for p in (path / "state").rglob("*") if p.is_file() and "/d/" in str(p)),
                  key=lambda p: p.stat().st_size)


def saved(tmp_path, step=7):
    state = {"w": jnp.arange(50_000, dtype=jnp.float32) + step, "b": jnp.ones(3, jnp.int32)}
    return state, ckpt.save(tmp_path, step, state, {"m": step}, keep=3)


def flip_byte(path):
    biggest = data_files(path)[-1]
    data = bytearray(biggest.read_bytes())
    data[len(data) // 2] ^= 0x01
    biggest.write_bytes(bytes(data))


def truncate(path):
    biggest = data_files(path)[-1]
    biggest.write_bytes(biggest.read_bytes()[: biggest.stat().st_size // 3])


def test_missing_directory_and_checkpoint(tmp_path):
    with pytest.raises(ckpt.CheckpointError, match="no checkpoint in .*nope"):
        ckpt.restore(tmp_path / "nope", {})
    with pytest.raises(ckpt.CheckpointError, match="no checkpoint in"):
        ckpt.restore_newest(tmp_path, {})
    state, _ = saved(tmp_path)
    with pytest.raises(ckpt.CheckpointError, match=r"no checkpoint .*8.*\[7\]"):
        ckpt.restore(tmp_path, state, step=8)
    assert issubclass(ckpt.CheckpointError, ValueError)


@pytest.mark.parametrize("damage,words", [
    (flip_byte, "checksum"),
    # orbax raises a bare Exception here: the reason must carry its message, not only its type
    (truncate, r"damaged.*\(Exception: Encountered error while reading array index.*\)$")])
def test_damaged_data_file_is_detected(tmp_path, damage, words):
    state, path = saved(tmp_path)
    damage(path)
    with pytest.raises(ckpt.CheckpointError, match=f"{path}.*{words}"):
        ckpt.restore(tmp_path, state)


def test_missing_state_files_are_detected(tmp_path):
    state, path = saved(tmp_path)
    for f in data_files(path):
        f.unlink()
    with pytest.raises(ckpt.CheckpointError, match=f"{path}.*damaged"):
        ckpt.restore(tmp_path, state)


def test_restore_newest_falls_back_past_damaged_ones(tmp_path, capfd):
    states = {s: saved(tmp_path, s)[0] for s in (10, 20, 30)}
    truncate(tmp_path / "30")
    flip_byte(tmp_path / "20")
    got = ckpt.restore_newest(tmp_path, states[10])
    assert got.step == 10 and got.metadata == {"m": 10}
    assert_bitwise_equal(got.state, states[10])
    assert [s for s, _ in got.skipped] == [30, 20]
    assert "damaged" in got.skipped[0][1] and "checksum" in got.skipped[1][1]
    err = capfd.readouterr().err
    assert "Traceback" not in err and "Task exception" not in err, err[-2000:]
    truncate(tmp_path / "10")
    with pytest.raises(ckpt.CheckpointError, match="restores"):
        ckpt.restore_newest(tmp_path, states[10])


def test_another_format_or_an_unreadable_meta_is_named_and_skipped(tmp_path):
    """A checkpoint whose meta records another checkpoint format, or whose meta file does not
    read, is refused with that reason; restore_newest then falls back to the older one."""
    states = {s: saved(tmp_path, s)[0] for s in (10, 20, 30)}
    meta = tmp_path / "30" / "meta" / "metadata"  # orbax's JsonSave of the checkpoint's meta
    record = json.loads(meta.read_text())
    assert record["format_version"] == ckpt.FORMAT_VERSION == 2
    meta.write_text(json.dumps(dict(record, format_version=1)))
    with pytest.raises(ckpt.CheckpointError,
                       match="30 has checkpoint format 1; this code reads format 2"):
        ckpt.restore(tmp_path, states[30])
    meta20 = tmp_path / "20" / "meta" / "metadata"
    meta20.write_text(meta20.read_text()[:20])
    with pytest.raises(ckpt.CheckpointError, match="20 is damaged: its metadata does not read"):
        ckpt.restore(tmp_path, states[20], step=20)
    got = ckpt.restore_newest(tmp_path, states[10])
    assert got.step == 10 and [s for s, _ in got.skipped] == [30, 20]
    assert_bitwise_equal(got.state, states[10])


QUIET_CHILD = textwrap.dedent("""
    import gc, pathlib, sys
    import jax.numpy as jnp
    from qttdm_jax import checkpoint as ckpt

    state = {"a": jnp.arange(2 * 32 * 64, dtype=jnp.float32).reshape(2, 32, 64),
             "b": jnp.ones((2, 32)), "k": jnp.zeros((2, 2), jnp.uint32)}
    for attempt in range(10):
        directory = pathlib.Path(sys.argv[1]) / str(attempt)
        ckpt.save(directory, 1, state, {})
        ckpt.save(directory, 2, state, {})
        data = max((f for f in (directory / "2").rglob("*") if f.is_file()),
                   key=lambda f: f.stat().st_size)
        data.write_bytes(data.read_bytes()[: data.stat().st_size // 3])
        assert ckpt.restore_newest(directory, state).step == 1
        gc.collect()
    print("done")
""")


def test_failed_restores_print_nothing_even_later(tmp_path):
    """A truncated data file makes orbax abandon reads whose coroutines and late tensorstore
    callbacks print tracebacks as unraisable exceptions, some after restore returned (seen in
    CI, about one process in ten); a user sees only the skipped checkpoint's line."""
    script = tmp_path / "child.py"
    script.write_text(QUIET_CHILD)
    env = dict(os.environ, PYTHONPATH=str(pathlib.Path(__file__).resolve().parents[1]),
               JAX_PLATFORMS="cpu")
    res = subprocess.run([sys.executable, str(script), str(tmp_path / "ckpt")], env=env,
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0 and "done" in res.stdout, res.stderr[-3000:]
    assert "Traceback" not in res.stderr and "Exception ignored" not in res.stderr, \
        res.stderr[-3000:]


@pytest.mark.parametrize("template,message", [
    ({"w": jnp.zeros(50_000)}, r"structure.*\['b'\]"),
    ({"w": jnp.zeros(50_000), "b": jnp.ones(3, jnp.int32), "c": jnp.zeros(1)},
     r"structure.*\['c'\]"),
    ({"w": jnp.zeros(49_999), "b": jnp.ones(3, jnp.int32)},
     r"\['w'\].*shape \(50000,\).*\(49999,\)"),
    ({"w": jnp.zeros(50_000, jnp.bfloat16), "b": jnp.ones(3, jnp.int32)},
     r"\['w'\].*float32.*bfloat16"),
])
def test_mismatched_template(tmp_path, template, message):
    _, path = saved(tmp_path)
    with pytest.raises(ckpt.CheckpointError, match=message) as info:
        ckpt.restore(tmp_path, template)
    assert str(path) in str(info.value)
