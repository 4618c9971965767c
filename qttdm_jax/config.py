"""Typed, frozen configuration for QT-TDM, with the paper's presets and strict overrides.

Every number that the paper fixes (Tables 1-4) is a default here; the per-task differences
(budget, Monte-Carlo returns for the sparse task, MetaWorld's QT learning-rate decay and slower
target updates) live in `TASK_PRESETS`.
"""

from __future__ import annotations

import dataclasses
import difflib
from dataclasses import dataclass, field
from typing import Any, Iterable

from envs import registry
from qttdm_jax import checks

# agent.kind -> (uses the TDM: trains it and plans with it, uses the QT): the paper's agent and
# its two modules alone, the ablations of Sec. IV-A (Baselines).
AGENT_KINDS = {"qt-tdm": (True, True), "tdm": (True, False), "qt": (False, True)}
AGENTS = tuple(AGENT_KINDS)
DTYPES = ("float32", "bfloat16")
ATTENTION = ("einsum", "xla", "cudnn")
SAMPLING = ("uniform", "return")

# the paper's nine tasks, from the one task table (envs/registry.py)
TASKS = registry.names()
METAWORLD_TASKS = registry.names("metaworld")


@dataclass(frozen=True)
class AgentConfig:
    """What is shared by the TDM, the QT and the planner."""

    kind: str = "qt-tdm"  # "qt-tdm" (paper), "tdm" (no terminal Q), "qt" (model-free)
    num_bins: int = 256  # K: bins per action dimension
    discount: float = 0.98  # gamma
    compute_dtype: str = "float32"  # matmul/activation dtype; parameters stay float32
    # Beyond the paper: TDM and QT see running-mean/std normalised observations and the TDM
    # predicts the normalised next state (qttdm_jax/normalizer.py). Off in the paper preset (the
    # authors' models see raw observations); on in `tiny`, whose small TDM cannot learn rewards
    # from raw DMC observations.
    obs_norm: bool = False
    # A speed option: the GPTs' attention as einsums (any backend, attention dropout) or through
    # jax.nn.dot_product_attention's "xla" / "cudnn" kernels (cuDNN needs bfloat16; training with
    # attention dropout keeps the einsums); `python -m experiments.bench_planning` compares them.
    attention: str = "einsum"

    def __post_init__(self):
        checks.section(self, "agent", {"kind": AGENTS, "compute_dtype": DTYPES,
                                       "attention": ATTENTION}, fraction="discount")
        checks.require(self.num_bins >= 2, "agent.num_bins", self.num_bins, "integers >= 2")

    @property
    def uses_tdm(self) -> bool:
        """Trains the TDM and plans with it (MPPI); "qt" does neither."""
        return AGENT_KINDS[self.kind][0]

    @property
    def uses_qt(self) -> bool:
        """Trains the QT; "tdm" does not."""
        return AGENT_KINDS[self.kind][1]

    plans = uses_tdm  # acts by planning through the TDM; otherwise greedily with the QT

    @property
    def terminal_value(self) -> bool:
        """Plans with the QT's terminal value (eq. 10) and QT-sampled sequences: "qt-tdm"."""
        return self.uses_tdm and self.uses_qt

    def unused(self, key: str) -> str | None:
        """Why the field `key` ("section.name") has no effect with this agent, or None."""
        section = key.partition(".")[0]
        if section == "qt" and not self.uses_qt:
            return f"agent {self.kind} has no Q-Transformer"
        acting = ("planner.explore_prob", "planner.epsilon_start", "planner.epsilon_end",
                  "planner.epsilon_decay")  # how any agent explores
        if section in ("tdm", "planner") and not self.uses_tdm and key not in acting:
            return f"agent {self.kind} has no TDM and does not plan"
        if key == "planner.num_qt_samples" and not self.terminal_value:
            return f"agent {self.kind} samples no action sequences from a Q-Transformer"
        return None


@dataclass(frozen=True)
class TDMConfig:
    """Transformer Dynamics Model (paper Tables 3-4)."""

    n_layer: int = 5
    n_head: int = 4
    d_model: int = 256
    context_steps: int = 20  # L: steps per training segment
    embd_pdrop: float = 0.1
    attn_pdrop: float = 0.1
    resid_pdrop: float = 0.1
    head_hidden: int = 512  # width of the next-state and reward MLPs
    head_layers: int = 3  # hidden layers in each head
    head_pdrop: float = 0.01
    state_coef: float = 1.0  # beta_1 in eq. 8
    reward_coef: float = 2.0  # beta_2 in eq. 8
    lr: float = 1e-4
    adam_b1: float = 0.9
    adam_b2: float = 0.99
    adam_eps: float = 1e-5
    weight_decay: float = 1e-6  # L2 added to the gradient, as torch's Adam does
    grad_clip: float = 30.0
    batch_size: int = 512

    def __post_init__(self):
        checks.section(self, "tdm", positive="n_layer n_head d_model context_steps head_hidden "
                       "head_layers batch_size lr grad_clip",
                       prob="embd_pdrop attn_pdrop resid_pdrop head_pdrop adam_b1 adam_b2",
                       nonneg="state_coef reward_coef weight_decay adam_eps")
        checks.require(self.d_model % self.n_head == 0, "tdm.n_head", self.n_head,
                       f"divisors of tdm.d_model={self.d_model}")


@dataclass(frozen=True)
class QTConfig:
    """Q-Transformer (paper Tables 3-4)."""

    n_layer: int = 2
    n_head: int = 8
    d_model: int = 128
    embd_pdrop: float = 0.1
    attn_pdrop: float = 0.1
    resid_pdrop: float = 0.1
    lr: float = 3e-4
    lr_decay: bool = False  # linear decay to 0 over the run (MetaWorld)
    adam_b1: float = 0.9
    adam_b2: float = 0.99
    adam_eps: float = 1e-5
    weight_decay: float = 1e-6
    grad_clip: float = 20.0
    batch_size: int = 512
    ema_tau: float = 0.005  # zeta
    target_update_every: int = 5  # updates between EMA steps (10 on MetaWorld)
    n_step: int = 3
    mc_lower_bound: bool = False  # max(bootstrap, Monte-Carlo return); sparse tasks
    # Q-Transformer's push of non-taken bins to 0 (off online, as in the authors' code): a mean
    # over both heads, batch and dimensions, where the authors' sum over batch and dimensions
    # of head 1 (x0.5) is about B*N/2 times larger for the same weight
    conservative_weight: float = 0.0

    def __post_init__(self):
        checks.section(self, "qt", positive="n_layer n_head d_model batch_size target_update_every "
                       "n_step lr grad_clip", prob="embd_pdrop attn_pdrop resid_pdrop adam_b1 "
                       "adam_b2", nonneg="weight_decay adam_eps conservative_weight",
                       fraction="ema_tau")
        checks.require(self.d_model % self.n_head == 0, "qt.n_head", self.n_head,
                       f"divisors of qt.d_model={self.d_model}")


@dataclass(frozen=True)
class PlannerConfig:
    """MPPI with a terminal Q-value (paper Algorithm 2, Table 2)."""

    horizon: int = 3  # H
    num_samples: int = 512  # J: Gaussian samples
    num_qt_samples: int = 24  # J_QT: sequences sampled with the QT and the TDM
    iterations: int = 6  # I
    num_elites: int = 64  # top-k
    temperature: float = 0.5  # tau in eq. 11
    init_std: float = 2.0  # sigma_0
    min_std: float = 0.05
    max_std: float = 2.0
    qt_random_prob: float = 0.1  # per-dimension random bins in the QT-sampled sequences
    explore_prob: float = 0.1  # per-dimension random bins on executed training actions
    use_kv_cache: bool = True  # chunked KV cache in rollouts (False: full recompute)
    # Epsilon-greedy training actions (the authors' Q-Transformer baseline): the whole executed
    # action is uniformly random with probability epsilon, which falls linearly from
    # epsilon_start to epsilon_end over the first epsilon_decay fraction of the budget.
    epsilon_start: float = 0.0
    epsilon_end: float = 0.0
    epsilon_decay: float = 0.5

    def __post_init__(self):
        checks.section(self, "planner", positive="horizon num_samples iterations num_elites "
                       "temperature init_std min_std max_std", nonneg="num_qt_samples",
                       prob="qt_random_prob explore_prob",
                       unit="epsilon_start epsilon_end epsilon_decay")
        checks.require(self.min_std <= self.max_std, "planner.min_std", self.min_std,
                       f"numbers <= planner.max_std={self.max_std}")


@dataclass(frozen=True)
class EnvConfig:
    """Environment overrides passed to `envs.make`; None keeps the task's paper default."""

    action_repeat: int | None = None
    episode_env_steps: int | None = None  # env steps per episode (1000 DMC, 200 MetaWorld)
    ls_iterations: int | None = None  # DMC solver line-search cap (None: the model's 50)
    reward_scale: float | None = None  # MetaWorld reward multiplier (authors' code: 0.5)
    workers: int | None = None  # MetaWorld simulator processes (None: 1, in this process)
    simulator: str | None = None  # DMC physics: "mjx" (None) or "mujoco" (MuJoCo C on the host)

    def __post_init__(self):  # the values: registry.settings, for the task they apply to
        checks.section(self, "env")

    def overrides(self) -> dict[str, Any]:
        return {k: v for k, v in dataclasses.asdict(self).items() if v is not None}


_ENV_KEYS = tuple(f.name for f in dataclasses.fields(EnvConfig))


@dataclass(frozen=True)
class TrainConfig:
    """Paper Algorithm 1 and the run around it."""

    env_steps: int = 500_000  # budget in env steps (action repeat included)
    seed_steps: int = 2000  # decisions of uniform random bins before planning
    updates_per_step: float = 1.0  # updates per decision of the episode just collected
    replay_sampling: str = "uniform"  # "uniform" or "return" (authors' return-weighted)
    buffer_episodes: int = 0  # capacity in episodes; 0: enough for the whole budget
    eval_every: int = 10_000  # env steps between evaluations
    eval_episodes: int = 10
    envs_per_seed: int = 1
    # iterations (an episode of each env) between checkpoints (0: at the end and on signal only)
    checkpoint_every: int = 10
    max_skipped_updates: int = 5  # consecutive non-finite updates that stop the run

    def __post_init__(self):
        checks.section(self, "train", {"replay_sampling": SAMPLING},
                       positive="env_steps eval_every eval_episodes envs_per_seed "
                       "max_skipped_updates updates_per_step",
                       nonneg="seed_steps buffer_episodes checkpoint_every")
        # an iteration stores its envs' episodes before any update: fewer slots lose some unseen
        if self.buffer_episodes:
            checks.require(self.buffer_episodes >= self.envs_per_seed, "train.buffer_episodes",
                           self.buffer_episodes, f"0 (the whole budget) or integers >= "
                           f"train.envs_per_seed={self.envs_per_seed}")


@dataclass(frozen=True)
class ExperimentConfig:
    task: str = "walker-walk"
    agent: AgentConfig = field(default_factory=AgentConfig)
    env: EnvConfig = field(default_factory=EnvConfig)
    tdm: TDMConfig = field(default_factory=TDMConfig)
    qt: QTConfig = field(default_factory=QTConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def __post_init__(self):
        checks.choice("config.task", self.task, TASKS)
        env = self.env.overrides()
        offered = [k for k in registry.overrides_of(self.task) if k in _ENV_KEYS]
        for key in env:  # a MetaWorld option on a DMC task, or the reverse
            if key not in offered:
                raise ValueError(f"key {key!r} of section 'env' does not apply to {self.task}: "
                                 f"accepted keys are {', '.join(offered)}")
        registry.settings(self.task, env, prefix="env.")
        p = self.planner
        if self.agent.plans:  # the elites are drawn from the sequences scored per iteration
            candidates = p.num_samples + self.qt_samples
            checks.require(p.num_elites <= candidates, "planner.num_elites", p.num_elites,
                           f"integers <= {candidates}, the sequences agent.kind="
                           f"{self.agent.kind!r} scores per iteration (planner.num_samples"
                           + (" + planner.num_qt_samples)" if self.agent.terminal_value else ")"))
            c = self.tdm.context_steps  # a rollout's positions must fit in the TDM's context
            checks.require(p.horizon <= c, "planner.horizon", p.horizon,
                           f"integers in [1, tdm.context_steps={c}] (raise tdm.context_steps "
                           "with it)")

    @property
    def qt_samples(self) -> int:
        """J_QT as a decision scores it: only an agent with the QT's terminal value samples
        sequences from the QT (Algorithm 2)."""
        return self.planner.num_qt_samples if self.agent.terminal_value else 0

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ExperimentConfig":
        """The inverse of `to_dict`, with `override`'s checks of sections, keys and values; a
        removed key that a saved run holds is dropped where its value is what the code now does."""
        return override(cls(), *current(flat(d)).items())


def flat(d: dict[str, Any]) -> dict[str, Any]:
    """A `to_dict()` dict as {"task": ..., "section.key": value, ...}."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update({f"{k}.{name}": x for name, x in v.items()})
        else:
            out[k] = v
    return out


RESUMABLE = ("train.env_steps", "env.workers")  # what a resumed run may change
# Keys removed from the config, with the value that a run saved before still reads as.
# planner.unroll_iterations (removed 2026-12-25): slower inside the training program (BENCHMARKS).
RETIRED = {"planner.unroll_iterations": False}


def current(items: dict[str, Any]) -> dict[str, Any]:
    """A saved run's `flat` config without the RETIRED keys that hold their retired value;
    ValueError naming one that holds another."""
    items = dict(items)
    for key, now in RETIRED.items():
        if key in items and (was := items.pop(key)) != now:
            raise ValueError(f"{key}={was!r}: the option is removed (only {now!r}, what every "
                             "run now does, is read)")
    return items


def differences(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    """Keys of two `to_dict()` dicts (both present) whose values differ, but for RESUMABLE."""
    fa, fb = flat(a), flat(b)
    return [k for k in fa if k in fb and k not in RESUMABLE and fa[k] != fb[k]]


_SECTIONS = tuple(f.name for f in dataclasses.fields(ExperimentConfig) if f.name != "task")

# Per-task differences from the defaults: paper Tables 1 and 4, and where the paper is silent
# the authors' code (return-weighted replay in their buffer.py, MetaWorld rewards x0.5 in their
# envs/meta_env.py).
_DMC = {"train.env_steps": 500_000, "train.replay_sampling": "return"}
_MW = {"train.env_steps": 1_000_000, "train.replay_sampling": "return", "qt.lr_decay": True,
       "qt.target_update_every": 10, "env.reward_scale": 0.5}
TASK_PRESETS: dict[str, dict[str, Any]] = {
    "walker-walk": dict(_DMC),
    "cheetah-run": dict(_DMC),
    "reacher-easy": {**_DMC, "qt.mc_lower_bound": True},
    **{t: dict(_MW) for t in METAWORLD_TASKS},
}

# Per-agent differences: the model-free baseline acts as the authors' Q-Transformer does
# (epsilon-greedy from 1.0 to 0.01 over the first half of training).
AGENT_PRESETS: dict[str, dict[str, Any]] = {
    "qt-tdm": {},
    "tdm": {},
    # and its QT's Adam keeps torch's default beta2 (the authors' Q-Transformer agent.py)
    "qt": {"planner.epsilon_start": 1.0, "planner.epsilon_end": 0.01, "planner.epsilon_decay": 0.5,
           "qt.adam_b2": 0.999},
}

# Size presets: "paper" is the default; "tiny" trains on a CPU in minutes.
SIZE_PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "tiny": {
        "tdm.n_layer": 1, "tdm.n_head": 2, "tdm.d_model": 32, "tdm.context_steps": 4,
        "tdm.head_hidden": 64, "tdm.head_layers": 2, "tdm.batch_size": 32, "tdm.lr": 1e-3,
        "qt.n_layer": 1, "qt.n_head": 2, "qt.d_model": 32, "qt.batch_size": 32, "qt.lr": 1e-3,
        "agent.num_bins": 32, "agent.obs_norm": True,
        "planner.num_samples": 64, "planner.num_qt_samples": 4, "planner.iterations": 2,
        "planner.num_elites": 8,
        "train.seed_steps": 500, "train.eval_every": 5_000, "train.eval_episodes": 2,
        "train.env_steps": 20_000, "train.checkpoint_every": 5,
    },
}


def _did_you_mean(key: str, keys: list[str]) -> str:
    """" (did you mean 'planner.horizon'?)" for the nearest key, by spelling or by its name alone
    (`horizon` for planner.horizon); "" when none is near."""
    name = key.rpartition(".")[2]
    near = (difflib.get_close_matches(key, keys, n=1, cutoff=0.75)
            or [k for k in keys if k.rpartition(".")[2] == name][:1])
    return f" (did you mean {near[0]!r}?)" if near else ""


_BOOLS = {"true": True, "1": True, "yes": True, "false": False, "0": False, "no": False}


def _parse_value(key: str, raw: str, tp: Any) -> Any:
    """Parse `raw` as the annotated type `tp` of field `key` (int, float, bool, str, or X | None)."""
    tp, optional = checks.optional_type(tp)
    if optional and raw.lower() in ("none", "null"):
        return None
    try:
        if tp is bool:
            return _BOOLS[raw.lower()]
        if tp is int:
            return checks.parse_int(raw)
        if tp is float:
            return float(raw)
        return raw
    except (KeyError, ValueError):
        accepted = checks.TYPES[tp][1]
        raise ValueError(f"invalid value {raw!r} for {key}: accepted values are {accepted}") from None


def _assignment(config: ExperimentConfig, assignment: str | tuple[str, Any]):
    """(section or None for the task, key, typed value) of one "section.key=value" or pair."""
    if isinstance(assignment, str):
        if "=" not in assignment:
            raise ValueError(f"override {assignment!r} must look like section.key=value")
        key, raw = assignment.split("=", 1)
        key, value, parse = key.strip(), raw.strip(), True
    else:
        (key, value), parse = assignment, False
    if key == "task":
        return None, key, value
    section, _, name = key.partition(".")
    def near() -> str:  # only for an error: every key, for the nearest one
        return _did_you_mean(key, [f"{sec}.{f.name}" for sec in _SECTIONS
                                   for f in dataclasses.fields(getattr(config, sec))])

    if section not in _SECTIONS:
        where = f" in {key!r}" if name else ""
        raise ValueError(f"unknown config section {section!r}{where}{near()}: "
                         f"accepted keys are section.key with section one of "
                         f"{', '.join(_SECTIONS)}")
    sub = getattr(config, section)
    fields = {f.name for f in dataclasses.fields(sub)}
    if name not in fields:
        raise ValueError(f"unknown config key {key!r}{near()}: accepted keys "
                         f"in {section!r} are {', '.join(sorted(fields))}")
    if parse:
        value = _parse_value(key, value, checks.type_hints(type(sub))[name])
    return section, name, value


def override(config: ExperimentConfig, *assignments: str | tuple[str, Any]) -> ExperimentConfig:
    """Return `config` with fields changed, e.g. ``override(c, "planner.horizon=9")``.

    Each assignment is "section.key=value" (value parsed by the field's type) or a
    ("section.key", value) pair with an already typed value; a later one wins over an earlier
    one of the same key. Each section is rebuilt once with all its changes, so its checks see the
    final values. Unknown sections and keys raise ValueError listing the accepted ones; invalid
    values raise the section's own ValueError. "task" and "agent.kind" are set as given, without
    the presets that `make_config` applies for them (`from_dict` needs that): for another task or
    agent, call `make_config` (which refuses them as overrides).
    """
    changes: dict[str, dict[str, Any]] = {}
    task = {}  # applied with the sections: the task's checks see its env section
    for a in assignments:
        section, name, value = _assignment(config, a)
        if section is None:
            task = {"task": value}
        else:
            changes.setdefault(section, {})[name] = value
    return dataclasses.replace(config, **task, **{
        section: dataclasses.replace(getattr(config, section), **kv)
        for section, kv in changes.items()})


def make_config(
    task: str = "walker-walk",
    agent: str = "qt-tdm",
    preset: str = "paper",
    overrides: Iterable[str | tuple[str, Any]] = (),
) -> ExperimentConfig:
    """The paper's configuration for `task`, then the size preset, then user overrides (which
    cannot change the task or the agent: their presets would be left behind)."""
    checks.choice("config.preset", preset, SIZE_PRESETS)
    overrides = list(overrides)
    config = ExperimentConfig(task=task, agent=AgentConfig(kind=agent))  # checks task and agent
    fixed = {(None, "task"): ("task", "--task", TASKS),
             ("agent", "kind"): ("agent.kind", "--agent", AGENTS)}
    for a in overrides:
        section, name, _ = _assignment(config, a)
        if (section, name) in fixed:
            key, flag, names = fixed[section, name]
            raise ValueError(f"{key} cannot be overridden (its preset would not follow): choose "
                             f"it with {flag}, one of {', '.join(names)}")
    config = override(config, *TASK_PRESETS[task].items(), *AGENT_PRESETS[agent].items(),
                      *SIZE_PRESETS[preset].items())
    return override(config, *overrides)
