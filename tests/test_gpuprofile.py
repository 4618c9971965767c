"""gpuprofile: kernels attributed to named scopes through the compiled HLO, and the card's turns.

References: op names and an HLO module written by hand, and the HLO that XLA:CPU compiles for a
GPT's gradient (the scopes of gpt.py must reach it, forward and backward)."""

import fcntl

import jax
import jax.numpy as jnp
import pytest

from experiments import gpuprofile
from qttdm_jax import gpt


def test_scope_of_unwraps_transformations_and_names_the_pass():
    f = gpuprofile.scope_of
    assert f("jit(update)/transpose(jvp(tdm_step))/attention/dot_general") == \
        "tdm_step/attention [backward]"
    assert f("jit(update)/tdm_step/jvp(dropout_rng)/while/body/closed_call/add") == \
        "tdm_step/dropout_rng [forward]"
    assert f("jit(many)/vmap(while)/body/eval_jaxpr/tdm_step/tdm_step/mlp/mul") == \
        "tdm_step/mlp [forward]"
    assert f("jit(f)/add") == "(unscoped) [forward]"


HLO = """HloModule jit_f, entry_computation_layout={()->f32[4]}

%fused_computation.3 (param_0: f32[4]) -> f32[4] {
  %param_0 = f32[4]{0} parameter(0)
  %a = f32[4]{0} multiply(%param_0, %param_0), metadata={op_name="jit(f)/jvp(step)/mlp/mul"}
  %b = f32[4]{0} add(%a, %a), metadata={op_name="jit(f)/jvp(step)/mlp/add"}
  ROOT %c = f32[4]{0} exponential(%b), metadata={op_name="jit(f)/jvp(step)/attention/exp"}
}

ENTRY %main.9 () -> f32[4] {
  %p = f32[4]{0} constant({1, 2, 3, 4})
  %loop_multiply_fusion.3 = f32[4]{0} fusion(%p), kind=kLoop, calls=%fused_computation.3, metadata={op_name="jit(f)/jvp(step)/attention/exp"}
  ROOT %custom-call.1 = f32[4]{0} custom-call(%loop_multiply_fusion.3), custom_call_target="__cublas$gemm", metadata={op_name="jit(f)/transpose(jvp(step))/qkv/dot_general"}
}
"""


def test_hlo_scopes_give_a_fusion_the_scope_of_most_of_its_ops():
    scopes = gpuprofile.hlo_scopes(HLO)
    # the kernel is named loop_multiply_fusion_3: '.' becomes '_'; two of its three ops are mlp
    assert scopes["loop_multiply_fusion_3"] == "step/mlp [forward]"
    assert scopes["custom-call_1"] == "step/qkv [backward]"


def test_the_scopes_of_the_gpt_reach_the_compiled_program():
    spec = gpt.GPTSpec(n_layer=1, n_head=2, d_model=16, max_len=8)
    params = gpt.init(spec, jax.random.key(0))
    x = jnp.ones((2, 8, 16))

    def loss(p):
        return jnp.sum(gpt.apply(spec, p, x)[0] ** 2)

    text = jax.jit(jax.grad(loss)).lower(params).compile().as_text()
    found = set(gpuprofile.hlo_scopes(text).values())
    for scope in ("qkv", "attention", "proj", "mlp"):
        assert any(s.startswith(scope + " [forward]") for s in found), (scope, found)
    assert any(s.endswith("[backward]") and "mlp" in s for s in found), found


def test_gpu_turn_holds_the_named_lock(tmp_path, monkeypatch):
    path = tmp_path / "gpu.lock"
    monkeypatch.setenv(gpuprofile.LOCK_ENV, str(path))
    with gpuprofile.gpu_turn():
        with open(path) as other, pytest.raises(BlockingIOError):
            fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)
    with open(path) as other:  # released after the turn
        fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)
    monkeypatch.delenv(gpuprofile.LOCK_ENV)
    path.unlink()
    with gpuprofile.gpu_turn():  # no lock named: nothing to wait for, no file made
        assert not path.exists()


def test_gpu_turn_waits_at_the_barrier_for_every_process(tmp_path):
    """A process that reaches its turn first times nothing until the N named have compiled: here
    a second process enters its turn only after this one (the other N - 1 = 1) arrives."""
    import os
    import subprocess
    import sys
    import time

    barrier, stamp = tmp_path / "barrier", tmp_path / "entered"
    env = dict(os.environ, **{gpuprofile.BARRIER_ENV: f"{barrier}:2",
                              gpuprofile.LOCK_ENV: str(tmp_path / "gpu.lock")})
    child = subprocess.Popen(
        [sys.executable, "-c", "import time; from experiments import gpuprofile\n"
         f"with gpuprofile.gpu_turn(): open({str(stamp)!r}, 'w').write(repr(time.time()))"],
        env=env)
    deadline = time.time() + 60
    while not (barrier.exists() and os.listdir(barrier)) and time.time() < deadline:
        time.sleep(0.1)  # the child has arrived (its import takes seconds)
    time.sleep(1.5)
    assert not stamp.exists() and child.poll() is None  # still waiting for this process
    arrived = time.time()
    (barrier / "this-process").touch()
    assert child.wait(timeout=60) == 0
    assert float(stamp.read_text()) >= arrived


def test_a_process_that_ends_without_a_turn_still_arrives(tmp_path):
    """One that fails or has nothing to time must not keep the others waiting: it counts itself
    in at exit, under its row's name, once however often it arrives (the lease script touches
    the name again when the row ends)."""
    import os
    import subprocess
    import sys

    barrier = tmp_path / "barrier"
    env = dict(os.environ, **{gpuprofile.BARRIER_ENV: f"{barrier}:3", gpuprofile.ROW_ENV: "r1"})
    r = subprocess.run([sys.executable, "-c", "from experiments import gpuprofile\n"
                        "gpuprofile.arrive()\nraise SystemExit(3)"], env=env)
    assert r.returncode == 3 and os.listdir(barrier) == ["r1"]
    bad = dict(os.environ, **{gpuprofile.BARRIER_ENV: "no-count"})
    r = subprocess.run([sys.executable, "-c", "from experiments import gpuprofile"], env=bad,
                       capture_output=True, text=True)
    assert r.returncode == 0 and not r.stderr  # named where it is used (below), not at import


def test_a_malformed_barrier_names_the_variable(monkeypatch):
    monkeypatch.setenv(gpuprofile.BARRIER_ENV, "/tmp/no-count")
    with pytest.raises(ValueError, match="QTTDM_BENCH_BARRIER.*DIR:N"):
        with gpuprofile.gpu_turn():
            pass


def test_per_call_divides_kernels_and_milliseconds():
    rows = [{"scope": "mlp [forward]", "kernels": 40, "ms": 8.0}]
    assert gpuprofile.per_call(rows, 20) == [{"scope": "mlp [forward]", "kernels": 2.0, "ms": 0.4}]
