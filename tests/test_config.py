"""Configuration: presets from the paper, strict overrides, round trip."""

import pytest

from qttdm_jax.config import ExperimentConfig, TASKS, make_config, override


def _section(section, **want):
    got = {k: getattr(section, k) for k in want}
    assert got == want


def test_paper_defaults_match_tables():
    """Every paper-given default, written out from the paper's Tables 2-4 and Algorithms 1-2 (and,
    where the paper is silent, the authors' config, marked)."""
    c = make_config("walker-walk")
    _section(c.agent, kind="qt-tdm", num_bins=256, discount=0.98)
    _section(c.tdm, n_layer=5, n_head=4, d_model=256, context_steps=20, embd_pdrop=0.1,
             attn_pdrop=0.1, resid_pdrop=0.1, head_hidden=512, head_layers=3, head_pdrop=0.01,
             state_coef=1.0,
             reward_coef=2.0, lr=1e-4, adam_b1=0.9, adam_b2=0.99, adam_eps=1e-5,
             weight_decay=1e-6, grad_clip=30.0, batch_size=512)
    _section(c.qt, n_layer=2, n_head=8, d_model=128, embd_pdrop=0.1, attn_pdrop=0.1,
             resid_pdrop=0.1, lr=3e-4, lr_decay=False, adam_b1=0.9, adam_b2=0.99, adam_eps=1e-5,
             weight_decay=1e-6, grad_clip=20.0, batch_size=512, ema_tau=0.005,
             target_update_every=5, n_step=3, mc_lower_bound=False,
             conservative_weight=0.0)  # the authors' weight: off online
    _section(c.planner, horizon=3, num_samples=512, num_qt_samples=24, iterations=6,
             num_elites=64, temperature=0.5, init_std=2.0, min_std=0.05, max_std=2.0,
             qt_random_prob=0.1,  # the authors' 10% random bins in QT-sampled sequences
             explore_prob=0.1)
    _section(c.train, env_steps=500_000, seed_steps=2000, updates_per_step=1.0, eval_every=10_000,
             eval_episodes=10, replay_sampling="return")  # the authors' return-weighted episodes


def test_task_presets():
    assert make_config("reacher-easy").qt.mc_lower_bound
    mw = make_config("mw-hammer")
    assert mw.train.env_steps == 1_000_000 and mw.qt.lr_decay and mw.qt.target_update_every == 10


@pytest.mark.parametrize(
    "assignment, words",
    [
        ("planner.hrizon=3", ["planner.hrizon", "horizon"]),
        ("nope.x=1", ["nope", "planner"]),
        ("tdm.n_head=3", ["tdm.n_head", "divisors"]),
        ("planner.horizon=abc", ["planner.horizon", "integers"]),
        ("planner.horizon=0", ["planner.horizon", "> 0"]),
        ("agent.kind=ppo", ["agent.kind", "qt-tdm"]),
        ("agent.attention=flash", ["agent.attention", "cudnn"]),
        ("train.replay_sampling=prioritised", ["train.replay_sampling", "uniform"]),
        ("planner.num_elites=10000", ["planner.num_elites"]),
        ("horizon", ["section.key=value"]),
    ],
)
def test_bad_overrides_name_the_field(assignment, words):
    with pytest.raises(ValueError) as err:
        override(make_config("walker-walk"), assignment)
    for w in words:
        assert w in str(err.value)


@pytest.mark.parametrize("raw, value", [("5e5", 500_000), ("2E3", 2000), ("500_000", 500_000),
                                        ("123456789012345678", 123456789012345678),
                                        ("1.23456789012345678e17", 123456789012345678),
                                        ("500k", 500_000), ("1M", 1_000_000),
                                        ("1.5m", 1_500_000),
                                        ("123456789012345678901234567891",
                                         123456789012345678901234567891)])
def test_an_integer_field_reads_exponent_and_suffix_forms_exactly(raw, value):
    # a float in between would round the last two (past 2**53)
    assert override(make_config("walker-walk"), f"train.env_steps={raw}").train.env_steps == value


@pytest.mark.parametrize("raw", ["1.5", "1e-1", "inf", "nan", "1e999999999", "0x10", "",
                                 "k", "1.0001k", "1e999999999k", "5g",
                                 "12345678901234567890123456789.1"])
def test_an_integer_field_refuses_what_is_not_one(raw):
    with pytest.raises(ValueError, match=r"for train\.env_steps: accepted values are integers"):
        override(make_config("walker-walk"), f"train.env_steps={raw}")


@pytest.mark.parametrize("task, assignment, words", [
    ("walker-walk", "env.workers=2", ["'workers' of section 'env'", "walker-walk",
                                      "accepted keys are action_repeat, episode_env_steps, "
                                      "simulator, ls_iterations"]),
    ("mw-hammer", "env.ls_iterations=2", ["'ls_iterations'", "reward_scale, workers"]),
    ("mw-hammer", "env.episode_env_steps=201", ["env.episode_env_steps=201",
                                                "env.action_repeat=2"]),
    ("cheetah-run", "env.simulator=gpu", ["invalid env.simulator='gpu'", "mjx, mujoco"]),
])
def test_env_overrides_are_checked_against_the_task_by_their_config_names(task, assignment,
                                                                           words):
    with pytest.raises(ValueError) as err:
        make_config(task, overrides=[assignment])
    for w in words:
        assert w in str(err.value)
    assert "max_lanes" not in str(err.value)  # the library's option, not the config's


@pytest.mark.parametrize("agent, samples, elites, accepted", [
    ("tdm", 4, 8, "integers <= 4"),  # the TDM alone scores only the sampled sequences
    ("qt-tdm", 4, 8, None),  # 4 sampled + 24 from the QT
    ("qt-tdm", 4, 30, "integers <= 28"),
    ("qt", 2, 8, None),  # the model-free QT never plans
])
def test_the_elites_are_checked_against_what_the_agent_scores(agent, samples, elites, accepted):
    over = [f"planner.num_samples={samples}", f"planner.num_elites={elites}"]
    if accepted is None:
        assert make_config("reacher-easy", agent, overrides=over).planner.num_elites == elites
    else:
        with pytest.raises(ValueError, match=f"invalid planner.num_elites={elites}: accepted "
                                             f"values are {accepted}"):
            make_config("reacher-easy", agent, overrides=over)


def test_a_buffer_holds_at_least_one_iterations_episodes():
    # an iteration stores envs_per_seed episodes before any update: a smaller buffer overwrote
    # some of them unseen, without a word
    over = ["train.envs_per_seed=3"]
    with pytest.raises(ValueError, match=r"invalid train.buffer_episodes=2: accepted values are "
                                         r"0 \(the whole budget\) or integers >= "
                                         r"train.envs_per_seed=3"):
        make_config("reacher-easy", overrides=over + ["train.buffer_episodes=2"])
    for ok in (0, 3):
        c = make_config("reacher-easy", overrides=over + [f"train.buffer_episodes={ok}"])
        assert c.train.buffer_episodes == ok


def test_speed_options_reach_the_models():
    from qttdm_jax import qt, tdm

    c = make_config("walker-walk", overrides=["agent.attention=cudnn"])
    assert tdm.TDMSpec.from_config(c, 24, 6).gpt_spec.attention == "cudnn"
    assert qt.QTSpec.from_config(c, 24, 6).gpt_spec.attention == "cudnn"


def test_a_run_saved_with_a_removed_option_still_reads():
    """A config.json written before planner.unroll_iterations was removed loads where it held
    the value every run now has, and names the key where it did not."""
    saved = make_config("walker-walk").to_dict()
    saved["planner"]["unroll_iterations"] = False
    assert ExperimentConfig.from_dict(saved) == make_config("walker-walk")
    saved["planner"]["unroll_iterations"] = True
    with pytest.raises(ValueError, match="planner.unroll_iterations=True.*removed"):
        ExperimentConfig.from_dict(saved)


def test_unknown_task_lists_valid_names():
    with pytest.raises(ValueError) as err:
        make_config("walker-run")
    assert "walker-walk" in str(err.value) and "mw-hammer" in str(err.value)


def test_override_parses_types_and_round_trips():
    c = make_config("cheetah-run", overrides=["planner.horizon=9", "qt.mc_lower_bound=true",
                                              "env.action_repeat=1", "tdm.lr=3e-4"])
    assert c.planner.horizon == 9 and c.qt.mc_lower_bound and c.env.overrides() == {"action_repeat": 1}
    assert c.tdm.lr == 3e-4
    assert ExperimentConfig.from_dict(c.to_dict()) == c
    hash(c)  # usable as a static jit argument
    assert len(TASKS) == 9


def test_paper_presets_follow_the_authors_where_the_paper_is_silent():
    for task in TASKS:
        c = make_config(task)
        assert c.train.replay_sampling == "return"  # their buffer.py: P(episode) ~ its return
        assert c.env.reward_scale == (0.5 if task.startswith("mw-") else None)
        assert c.planner.epsilon_start == 0.0  # planning agents explore by random bins only
    q = make_config("walker-walk", "qt")
    p = q.planner
    assert (p.epsilon_start, p.epsilon_end, p.epsilon_decay) == (1.0, 0.01, 0.5)
    assert q.qt.adam_b2 == 0.999 and make_config("walker-walk").qt.adam_b2 == 0.99
    # uniform replay stays an option, and the MetaWorld scale is a field --set reaches
    assert make_config("cheetah-run", overrides=["train.replay_sampling=uniform"]).train.replay_sampling == "uniform"
    assert make_config("mw-hammer", overrides=["env.reward_scale=1"]).env.overrides()["reward_scale"] == 1.0
    with pytest.raises(ValueError, match="env.reward_scale"):
        make_config("mw-hammer", overrides=["env.reward_scale=-1"])
    assert make_config("mw-hammer", overrides=["env.workers=8"]).env.overrides()["workers"] == 8
    with pytest.raises(ValueError, match="env.workers"):
        make_config("mw-hammer", overrides=["env.workers=0"])


def test_overrides_of_one_section_are_checked_together():
    # valid only once both are applied: the paper's num_elites (64) exceeds 16 + 24 samples
    c = make_config("walker-walk", overrides=["planner.num_samples=16", "planner.num_elites=4",
                                              "planner.num_qt_samples=2"])
    assert (c.planner.num_samples, c.planner.num_elites, c.planner.num_qt_samples) == (16, 4, 2)
    with pytest.raises(ValueError, match="planner.num_elites"):
        make_config("walker-walk", overrides=["planner.num_samples=16", "planner.num_qt_samples=2"])
    assert override(make_config("walker-walk"), "planner.horizon=4", "planner.horizon=5").planner.horizon == 5


def test_a_horizon_beyond_the_tdms_context_is_refused_unless_nothing_rolls_out():
    """A rollout of H steps needs H*(N+1) of the TDM's context_steps*(N+1) positions."""
    with pytest.raises(ValueError, match=r"planner.horizon=5.*tdm.context_steps=4"):
        make_config("walker-walk", preset="tiny", overrides=["planner.horizon=5"])
    both = make_config("walker-walk", preset="tiny",
                       overrides=["planner.horizon=5", "tdm.context_steps=5"])
    assert (both.planner.horizon, both.tdm.context_steps) == (5, 5)
    assert make_config("walker-walk", "qt", "tiny", ["planner.horizon=5"]).planner.horizon == 5


@pytest.mark.parametrize("value", ["inf", "-inf", "nan"])
def test_a_number_field_takes_finite_numbers_only(value):
    with pytest.raises(ValueError, match=f"train.updates_per_step={value}.*finite numbers"):
        make_config("walker-walk", overrides=[f"train.updates_per_step={value}"])


@pytest.mark.parametrize("assignment, flag", [("task=cheetah-run", "--task"),
                                              (" agent.kind =qt", "--agent"),
                                              (("agent.kind", "tdm"), "--agent")])
def test_the_task_and_agent_are_not_overrides(assignment, flag):
    """Their presets would stay the first task's and agent's: reacher's mc_lower_bound on
    cheetah, the QT-TDM's epsilon and Adam beta2 on the model-free QT."""
    with pytest.raises(ValueError, match=f"cannot be overridden.*{flag}"):
        make_config("reacher-easy", overrides=[assignment])


@pytest.mark.parametrize("agent, key, words", [
    ("tdm", "qt.lr", "no Q-Transformer"),
    ("tdm", "planner.num_qt_samples", "samples no action sequences"),
    ("qt", "tdm.n_layer", "no TDM"),
    ("qt", "planner.horizon", "does not plan"),
    ("qt", "planner.num_qt_samples", "does not plan"),
    ("tdm", "tdm.lr", None), ("tdm", "planner.horizon", None), ("qt", "qt.lr", None),
    ("qt-tdm", "qt.lr", None), ("qt-tdm", "planner.num_qt_samples", None),
    ("qt", "train.env_steps", None), ("tdm", "agent.num_bins", None),
    # how every agent explores, the QT's epsilon-greedy baseline among them
    ("qt", "planner.explore_prob", None), ("qt", "planner.epsilon_start", None),
])
def test_fields_an_agent_never_reads_are_named(agent, key, words):
    why = make_config("reacher-easy", agent, "tiny").agent.unused(key)
    assert why is None if words is None else words in why


@pytest.mark.parametrize("assignment, near", [
    ("planner.horizn=3", "planner.horizon"),  # a typo
    ("tdm.n_layers=2", "tdm.n_layer"),
    ("planer.horizon=3", "planner.horizon"),  # a typo in the section
    ("horizon=3", "planner.horizon"),  # the name alone: the one key so named
])
def test_an_unknown_key_names_the_nearest_one(assignment, near):
    with pytest.raises(ValueError, match=f"did you mean '{near}'"):
        override(make_config("walker-walk"), assignment)


def test_a_key_near_none_gets_no_suggestion():
    with pytest.raises(ValueError) as err:
        override(make_config("walker-walk"), "foo.bar=1")
    assert "did you mean" not in str(err.value)
