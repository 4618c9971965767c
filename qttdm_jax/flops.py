"""Analytic FLOP counts of the models, a planning decision and a training update (printed for a
configuration by `python -m experiments.describe`).

Convention: a multiply-add is 2 FLOPs; only matrix products count (not the O(T*D) rest, which
tests/test_tdm.py bounds against XLA's cost analysis);
attention is counted causally (token i of a chunk after P cached tokens scores P+i+1 keys), per
sequence (batch 1) unless a batch is named.
"""

from __future__ import annotations

from qttdm_jax.config import PlannerConfig
from qttdm_jax.gpt import GPTSpec
from qttdm_jax.qt import QTSpec
from qttdm_jax.tdm import LAST_ROW, TDMSpec, step_rows


def gpt_forward(spec: GPTSpec, new_tokens: int, prefix_tokens: int = 0,
                rows: slice | None = None) -> int:
    """One GPT call over `new_tokens` tokens appended after `prefix_tokens` cached ones, whose
    output is read at the chunk positions `rows` (default all; the slice `gpt.apply` takes).

    Per layer and token: QKV 6D^2, output projection 2D^2 and MLP 16D^2, plus attention 4D per
    causal (query, key) pair, chunk position i scoring P + i + 1 keys; the last layer does the
    QKV of every token and the rest for `rows` only.
    """
    T, P, D = new_tokens, prefix_tokens, spec.d_model
    rows = range(T)[slice(None) if rows is None else rows]

    def attention(positions):
        return 4 * D * sum(P + i + 1 for i in positions)

    layer = 24 * T * D * D + attention(range(T))
    last = 6 * T * D * D + 18 * len(rows) * D * D + attention(rows)
    return (spec.n_layer - 1) * layer + last


def _mlp(sizes) -> int:
    return 2 * sum(a * b for a, b in zip(sizes[:-1], sizes[1:]))


def tdm_heads(spec: TDMSpec) -> int:
    """Next-state and reward heads on one hidden state."""
    c = spec.cfg
    hidden = [c.d_model] + [c.head_hidden] * c.head_layers
    return _mlp(hidden + [spec.obs_size]) + _mlp(hidden + [1])


def tdm_forward(spec: TDMSpec, steps: int) -> int:
    """`tdm.forward` over one segment of `steps` steps (heads at every step, read at each step's
    last token)."""
    n = spec.tokens_per_step
    return (steps * 2 * spec.obs_size * spec.cfg.d_model
            + gpt_forward(spec.gpt_spec, steps * n, rows=step_rows(spec))
            + steps * tdm_heads(spec))


def tdm_rollout(spec: TDMSpec, horizon: int, use_cache: bool = True) -> int:
    """`tdm.rollout` of one sequence: H calls of N+1 tokens after t(N+1) cached ones, or (no cache)
    H calls over the whole (t+1)(N+1)-token prefix; heads once per step either way."""
    n, emb = spec.tokens_per_step, 2 * spec.obs_size * spec.cfg.d_model
    if use_cache:
        calls = (emb + gpt_forward(spec.gpt_spec, n, t * n, LAST_ROW)
                 for t in range(horizon))
    else:
        calls = ((t + 1) * emb + gpt_forward(spec.gpt_spec, (t + 1) * n, rows=LAST_ROW)
                 for t in range(horizon))
    return sum(calls) + horizon * tdm_heads(spec)


def qt_heads(spec: QTSpec) -> int:
    """Both Q heads on one hidden state."""
    D, K = spec.cfg.d_model, spec.num_bins
    return 2 * _mlp([D, D, K])


def qt_forward(spec: QTSpec, tokens: int | None = None) -> int:
    """`qt.q_values` on one state: `tokens` (default N) tokens, heads on each."""
    T = spec.action_size if tokens is None else tokens
    return (2 * spec.obs_size * spec.cfg.d_model + gpt_forward(spec.gpt_spec, T)
            + T * qt_heads(spec))


def qt_greedy(spec: QTSpec) -> int:
    """`qt.greedy` on one state: N calls of one token after i cached ones."""
    return 2 * spec.obs_size * spec.cfg.d_model + sum(
        gpt_forward(spec.gpt_spec, 1, i) + qt_heads(spec) for i in range(spec.action_size))


def planning(planner: PlannerConfig, tdm_spec: TDMSpec, qt_spec: QTSpec | None = None,
             use_cache: bool | None = None) -> dict:
    """One planning decision (paper Algorithm 2): a dict of FLOP totals and sequential model
    calls (calls batched over sequences).

    With a QT (`qt_spec`), as the planner: the J_QT QT-sampled sequences once per decision (H
    greedy decodes and TDM steps, then the terminal decode), and I iterations of J Gaussian
    rollouts of H steps, each with a terminal decode; without (agent "tdm"), the rollouts only.
    `use_cache` (default: `planner.use_kv_cache`) is the Gaussian rollouts' KV cache; the QT
    decodes and the QT-sampled sequences always use theirs.
    """
    use_cache = planner.use_kv_cache if use_cache is None else use_cache
    H, I, J = planner.horizon, planner.iterations, planner.num_samples
    jq, N, dec = ((planner.num_qt_samples, qt_spec.action_size, qt_greedy(qt_spec))
                  if qt_spec is not None else (0, 0, 0))
    rollouts = I * J * tdm_rollout(tdm_spec, H, use_cache)
    terminal = I * J * dec
    sampling = jq * (tdm_rollout(tdm_spec, H, True) + (H + 1) * dec)
    return {"flops": rollouts + terminal + sampling, "rollout_flops": rollouts,
            "terminal_flops": terminal, "qt_sampling_flops": sampling,
            "tdm_calls": I * H + (H if jq else 0),
            "qt_calls": I * N + ((H + 1) * N if jq else 0),
            "rollouts": I * J + jq}


def update(tdm_spec: TDMSpec | None, qt_spec: QTSpec | None, tdm_batch: int | None = None) -> dict:
    """One training update: TDM and/or QT forward + backward (~3x forward), plus the QT's two
    target forwards (all N tokens at s_t, the state token at s_{t+n}) without backward; batches
    of the specs' configs (the TDM's: `tdm_batch` if given), TDM segments of `context_steps`."""
    out = {"tdm_flops": 0, "qt_flops": 0}
    if tdm_spec is not None:
        B = tdm_spec.cfg.batch_size if tdm_batch is None else tdm_batch
        out["tdm_flops"] = 3 * B * tdm_forward(tdm_spec, tdm_spec.cfg.context_steps)
    if qt_spec is not None:
        out["qt_flops"] = qt_spec.cfg.batch_size * (4 * qt_forward(qt_spec) + qt_forward(qt_spec, 1))
    out["flops"] = out["tdm_flops"] + out["qt_flops"]
    return out
