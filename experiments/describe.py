"""Print one JSON object describing a configuration's models and their compute.

    python -m experiments.describe --task walker-walk [--agent qt-tdm] [--preset paper]
                                   [--set planner.horizon=5 ...]

Parameter counts come from the real `init` functions through `jax.eval_shape` (nothing is
allocated), FLOPs from `qttdm_jax.flops`, sizes from the task table (`envs.registry.spec`), so
neither MJX nor MetaWorld is needed.
"""

from __future__ import annotations

import argparse
import json

import jax

from envs import registry
from experiments import Parser, fail, run_main
from qttdm_jax import flops, models, qt, tdm
from qttdm_jax.config import AGENTS, SIZE_PRESETS, TASKS, make_config
from qttdm_jax.train import make_schedule

def task_sizes(task: str) -> tuple[int, int]:
    """(observation size M, action size N) of a task, from the task table."""
    spec = registry.spec(task)
    return spec.observation_size, spec.action_size


def count_params(init_fn, spec) -> int:
    shapes = jax.eval_shape(lambda k: init_fn(spec, k), jax.random.key(0))
    return int(sum(x.size for x in jax.tree.leaves(shapes)))


def describe(task: str, agent: str = "qt-tdm", preset: str = "paper", overrides=()) -> dict:
    """The description as a dict (see the module docstring). Unknown names raise ValueError."""
    cfg = make_config(task, agent, preset, overrides)
    make_schedule(cfg)  # what train would refuse
    M, N = task_sizes(task)
    uses_tdm, uses_qt = cfg.agent.uses_tdm, cfg.agent.uses_qt
    tdm_spec, qt_spec = models.make_specs(cfg, M, N)
    tdm_params = count_params(tdm.init, tdm_spec) if uses_tdm else 0
    qt_params = count_params(qt.init, qt_spec) if uses_qt else 0
    p = cfg.planner
    out = {
        "task": task, "agent": cfg.agent.kind, "preset": preset,
        "obs_size": M, "action_size": N, "num_bins": cfg.agent.num_bins,
        "compute_dtype": cfg.agent.compute_dtype,
        "tdm_params": tdm_params, "qt_params": qt_params, "total_params": tdm_params + qt_params,
        # the sequence lengths of the models the agent has (0: it has none)
        "tokens_per_step": tdm_spec.tokens_per_step * uses_tdm,
        "tdm_training_tokens": cfg.tdm.context_steps * tdm_spec.tokens_per_step * uses_tdm,
        "qt_tokens": N * uses_qt,
    }
    if cfg.agent.plans:
        value = qt_spec if cfg.agent.terminal_value else None
        cost = flops.planning(p, tdm_spec, value)
        other = flops.planning(p, tdm_spec, value, use_cache=not p.use_kv_cache)
        out["planning"] = {
            "horizon": p.horizon, "samples": p.num_samples,
            "qt_samples": cfg.qt_samples, "iterations": p.iterations,
            "rollouts": cost["rollouts"],
            "context_tokens_per_rollout": p.horizon * tdm_spec.tokens_per_step,
            "kv_cache": p.use_kv_cache,
            "tdm_calls": cost["tdm_calls"], "qt_calls": cost["qt_calls"],
            "sequential_calls": cost["tdm_calls"] + cost["qt_calls"],
            "flops": cost["flops"],
            "flops_breakdown": {k: v for k, v in cost.items() if k.endswith("_flops")},
            ("flops_without_cache" if p.use_kv_cache else "flops_with_cache"): other["flops"],
        }
    else:  # model-free: one greedy QT decode per decision
        out["planning"] = {"horizon": 0, "samples": 0, "qt_samples": 0, "iterations": 0,
                           "tdm_calls": 0, "qt_calls": N, "sequential_calls": N,
                           "flops": flops.qt_greedy(qt_spec)}
    upd = flops.update(tdm_spec if uses_tdm else None, qt_spec if uses_qt else None)
    out["update_flops"] = upd["flops"]
    out["update_flops_breakdown"] = {"tdm": upd["tdm_flops"], "qt": upd["qt_flops"]}
    return out


def main(argv=None) -> int:
    ap = Parser(prog="python -m experiments.describe", description=__doc__,
                formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", required=True, help="one of " + ", ".join(TASKS))
    ap.add_argument("--agent", default="qt-tdm",
                    help="one of " + ", ".join(AGENTS) + " (default: qt-tdm)")
    ap.add_argument("--preset", default="paper",
                    help="one of " + ", ".join(SIZE_PRESETS) + " (default: paper)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="config override, e.g. planner.horizon=5 (repeatable)")
    args = ap.parse_args(argv)
    try:
        out = describe(args.task, args.agent, args.preset, args.overrides)
    except ValueError as e:
        return fail(e)
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    run_main(main)
