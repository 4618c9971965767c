"""Planning throughput: full decisions (paper Algorithm 2) against the number of agents.

    python -m experiments.bench_planning --task walker-walk --batch 1,8,64,256 \
        --precision float32,bfloat16 --kv-cache on,off --horizons 3,9 --plot out.png

B independent agents (own parameters, observation, warm start and key) make `--decisions`
decisions in one jitted `lax.scan`; after a warm-up, the median of `--repeats` calls gives ms per
batched decision, decisions/s and TFLOP/s against `qttdm_jax.flops` (matrix products only);
compile time is timed apart. A speed option is `--set agent.attention=cudnn` (or xla; cuDNN
needs bfloat16).
"""

from __future__ import annotations

import argparse
import itertools
import json
import os

import jax
import jax.numpy as jnp

from experiments import (Parser, check_output, fail, inform, int_in, names_of, positive_int,
                         positive_ints, run_main, set_keys)
from experiments.describe import task_sizes
from experiments.gpuprofile import compiled, device_profile, per_call, timed
from experiments.runlog import format_table, write_json_atomic
from qttdm_jax import flops, models, normalizer, planner, qt, tdm
from qttdm_jax.config import AGENTS, SIZE_PRESETS, TASKS, make_config, override


def _params(tdm_spec, qt_spec, batch: int):
    """Stacked parameters of `batch` agents, perturbed so that no weight is exactly zero."""
    def one(key):
        k1, k2, k3 = jax.random.split(key, 3)
        p = {"tdm": tdm.init(tdm_spec, k1), "qt": qt.init(qt_spec, k2)}
        leaves, tree = jax.tree.flatten(p)
        keys = jax.random.split(k3, len(leaves))
        p = jax.tree.unflatten(tree, [x + 0.02 * jax.random.normal(k, x.shape, x.dtype)
                                      for x, k in zip(leaves, keys)])
        # statistics of one unit-Gaussian batch, so that agent.obs_norm does real work
        obs = jax.random.normal(k3, (64, tdm_spec.obs_size))
        return dict(p, obs_norm=normalizer.update(normalizer.init(tdm_spec.obs_size), obs))
    return jax.jit(jax.vmap(one))(jax.random.split(jax.random.PRNGKey(0), batch))


def decision_scan(config, bundle, action_size: int, decisions: int):
    """(params, obs, key) -> the actions of `decisions` planning decisions from one state."""
    def run(params, obs, key):
        def one(ps, j):
            k = jax.random.fold_in(key, j)
            a, ps, _ = planner.act(config, bundle, params, ps, obs, k, True)
            return ps, a
        return jax.lax.scan(one, planner.init_state(config, action_size), jnp.arange(decisions))[1]
    return run


def bench_one(config, batch: int, decisions: int, repeats: int, profile: bool = False) -> dict:
    M, N = task_sizes(config.task)
    tdm_spec, qt_spec = models.make_specs(config, M, N)
    bundle = models.make_models(config, tdm_spec, qt_spec)
    params = _params(tdm_spec, qt_spec, batch)
    obs = jax.random.normal(jax.random.PRNGKey(1), (batch, M))
    keys = jax.random.split(jax.random.PRNGKey(2), batch)

    fn, compile_s = compiled(jax.vmap(decision_scan(config, bundle, N, decisions)), params, obs,
                             keys)
    t = timed(fn, params, obs, keys, repeats=repeats) / decisions
    if not config.agent.plans:
        per_decision = flops.qt_greedy(qt_spec)
    else:
        value = qt_spec if config.agent.terminal_value else None
        per_decision = flops.planning(config.planner, tdm_spec, value)["flops"]
    row = {"batch": batch, "horizon": config.planner.horizon,
            "precision": config.agent.compute_dtype, "kv_cache": config.planner.use_kv_cache,
            "attention": config.agent.attention,
            "ms_per_decision": 1e3 * t, "decisions_per_s": batch / t,
            "tflops": batch * per_decision / t / 1e12, "compile_s": compile_s,
            "flops_per_decision": per_decision}
    if profile:
        prof = device_profile(fn, params, obs, keys, hlo_text=fn.as_text())
        if prof:
            row.update(kernels_per_decision=prof["kernels"] / decisions,
                       gpu_busy_ms_per_decision=prof["busy_ms"] / decisions,
                       mean_kernel_us=prof["mean_kernel_us"],
                       gpu_busy_fraction=prof["busy_ms"] / prof["wall_ms"],
                       top_kernels=prof["top_kernels"],
                       **({"by_scope": per_call(prof["by_scope"], decisions)}
                          if "by_scope" in prof else {}))
    return row


def plot(results: list[dict], path: str, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 4))
    keyf = lambda r: (r["horizon"], r["precision"], r["kv_cache"])  # noqa: E731
    for (h, pr, kv), rows in itertools.groupby(sorted(results, key=keyf), key=keyf):
        rows = sorted(rows, key=lambda r: r["batch"])
        ax.plot([r["batch"] for r in rows], [r["decisions_per_s"] for r in rows], marker="o",
                label=f"H={h}, {pr}" + ("" if kv else ", no cache"))
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xlabel("agents planning at once (batch)")
    ax.set_ylabel("decisions / s")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


class _WithDefaults(argparse.HelpFormatter):
    """--help gives each flag's default: a bare call times the paper's sizes, a GPU's work."""

    def _get_help_string(self, action):
        d = action.default
        if d is None or isinstance(d, bool) or d == [] or d == argparse.SUPPRESS:
            return action.help
        text = ",".join(map(str, d)) if isinstance(d, list) else str(d)
        return f"{action.help} (default: {text.replace('%', '%%')})"


def parser(module: str, doc: str, *, precision: str, decisions: int, repeats: int,
           profile: str, least_decisions: int = 1) -> argparse.ArgumentParser:
    """The options that bench_planning and bench_train share, with this tool's defaults."""
    p = Parser(prog=f"python -m {module}", description=doc.split("\n")[0],
               formatter_class=_WithDefaults)
    p.add_argument("--task", default="walker-walk", choices=TASKS, help="the task's sizes")
    p.add_argument("--agent", default="qt-tdm", choices=AGENTS, help="the agent")
    p.add_argument("--precision", default=precision,
                   help="compute dtypes (float32 and/or bfloat16), comma-separated")
    p.add_argument("--preset", default="paper", choices=tuple(SIZE_PRESETS),
                   help="model and planner sizes (tiny: a CPU's)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="config override (repeatable)")
    p.add_argument("--decisions", type=int_in(least_decisions), default=decisions,
                   help="decisions per timed call" + (" (0: none timed)" if least_decisions == 0
                                                      else ""))
    p.add_argument("--repeats", type=positive_int, default=repeats,
                   help="timed calls; their median is reported")
    p.add_argument("--profile", action="store_true", help=profile)
    p.add_argument("--json", help="write the results here")
    return p


def refuse_set_of(args, flags: dict[str, str]) -> None:
    """ValueError for a --set of a field this tool sets from its own flag (`flags`: field ->
    flag), which would win over it without a word."""
    for key in set_keys(args.set):
        if key in flags:
            raise ValueError(f"--set {key} is given here by {flags[key]}: use {flags[key]} "
                             "(comma-separated values are timed in turn)")


def dump(args, results: list[dict], **extra) -> None:
    """After each row: print it as a JSON line on stderr and write `--json` (the common keys and
    `extra`), if given, so that a run cut short (a lease's time limit) keeps what it measured."""
    inform(json.dumps(results[-1]))
    if args.json:
        import qttdm_jax

        write_json_atomic(args.json, {"device": jax.devices()[0].device_kind,
                                      "package": os.path.dirname(qttdm_jax.__file__),
                                      "task": args.task,
                                      "agent": args.agent, "preset": args.preset,
                                      "overrides": args.set, "results": results, **extra})


def report(args, results: list[dict], columns) -> str:
    """Print the device line and the table of `results` (`dump` wrote --json after the last
    row); returns the device's name."""
    device = jax.devices()[0].device_kind
    print(f"device: {device}; task {args.task}, agent {args.agent}, preset {args.preset}")
    print(format_table(results, columns))
    return device


COLUMNS = ("batch", "horizon", "precision", "kv_cache", "ms_per_decision", "decisions_per_s",
           "tflops", "compile_s")


def main(argv=None) -> int:
    p = parser("experiments.bench_planning", __doc__, precision="float32", decisions=10, repeats=5,
               profile="also trace one call: kernels and GPU-busy time per decision")
    p.add_argument("--batch", type=positive_ints, default=[1, 8, 64, 256],
                   help="comma-separated agent counts")
    p.add_argument("--kv-cache", type=names_of("on", "off"), default="on",
                   help="on and/or off, comma-separated")
    p.add_argument("--horizons", type=positive_ints, help="comma-separated horizons (default: "
                                                          "the config's)")
    p.add_argument("--plot", help="write decisions/s against batch here (png/pdf/svg)")
    args = p.parse_args(argv)
    try:
        refuse_set_of(args, {"agent.compute_dtype": "--precision",
                             "planner.use_kv_cache": "--kv-cache"})
        base = make_config(args.task, args.agent, args.preset, args.set)
        if not base.agent.plans and (args.horizons or args.kv_cache != ["on"]):
            raise ValueError(f"--horizons and --kv-cache do not apply to --agent {args.agent}, "
                             "which acts greedily without planning: every row would time the "
                             "same program")
        horizons = args.horizons or [base.planner.horizon]
        configs = []
        for h, pr, kv in itertools.product(horizons, args.precision.split(","), args.kv_cache):
            c = override(base, ("planner.horizon", h), ("agent.compute_dtype", pr),
                         ("planner.use_kv_cache", kv == "on"))
            models.make_models(c, *models.make_specs(c, *task_sizes(c.task)))  # its checks
            configs.append(c)
        for flag, path in (("--json", args.json), ("--plot", args.plot)):
            if path is not None:
                check_output(path, flag, image=flag == "--plot")
    except ValueError as e:
        return fail(e)
    results = []
    for c in configs:
        for b in args.batch:
            results.append(bench_one(c, b, args.decisions, args.repeats, args.profile))
            dump(args, results, precision=args.precision, config=configs[0].to_dict())
    cols = COLUMNS + tuple(k for k in ("kernels_per_decision", "gpu_busy_ms_per_decision",
                                       "gpu_busy_fraction") if any(k in r for r in results))
    device = report(args, results, cols)
    if args.plot:
        plot(results, args.plot, f"{args.task} / {args.agent} on {device}")
    return 0


if __name__ == "__main__":
    run_main(main)
