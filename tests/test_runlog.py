"""`experiments.runlog`: a chunk's stacked metrics become the rows of metrics.csv and eval.csv,
each cell the value of its own seed, iteration and env (hand-made arrays, every cell distinct)."""

import numpy as np

from experiments.runlog import rows_from_eval, rows_from_metrics

S, NUM, E = 2, 3, 2  # seeds, iterations in the chunk, envs per seed
SEEDS = [5, 7]
UPDATE_METRICS = {"tdm_loss": "tdm_loss", "state_loss": "state_loss",
                  "reward_loss": "reward_loss", "qt_loss": "qt_loss",
                  "tdm_grad_norm": "tdm_grad_norm", "qt_grad_norm": "qt_grad_norm",
                  "skipped": "skipped_updates"}


def cell(k, s, j, e=0):
    """A value that names its metric (k), seed, iteration and env."""
    return 1000 * k + 100 * s + 10 * j + e


def test_metrics_rows_hold_each_seed_iteration_and_env_of_the_chunk():
    idx = np.indices((S, NUM))
    idx_e = np.indices((S, NUM, E))
    metrics = {"iteration": 4 + idx[1], "env_step": 400 * (5 + idx[1]),
               "episode_return": cell(1, *idx_e) + 0.5, "success": cell(2, *idx_e) + 0.25,
               "physics_errors": cell(3, *idx_e)}
    for k, name in enumerate(UPDATE_METRICS, start=4):
        metrics[name] = cell(k, *idx) + (0.0 if name == "skipped" else 0.125)
    rows = rows_from_metrics(metrics, SEEDS)
    assert len(rows) == S * NUM * E
    want = []
    for s in range(S):  # seed, then iteration, then env: the order a reader expects
        for j in range(NUM):
            for e in range(E):
                row = {"seed": SEEDS[s], "iteration": 4 + j, "env": e, "env_step": 400 * (5 + j),
                       "episode_return": cell(1, s, j, e) + 0.5,
                       "success": cell(2, s, j, e) + 0.25, "physics_errors": cell(3, s, j, e)}
                for k, (name, col) in enumerate(UPDATE_METRICS.items(), start=4):
                    row[col] = cell(k, s, j) + (0 if name == "skipped" else 0.125)
                want.append(row)
    assert rows == want
    assert all(type(r["skipped_updates"]) is int and type(r["physics_errors"]) is int
               for r in rows)  # counts are written as integers


def test_eval_rows_hold_each_seeds_evaluation():
    ev = {"iteration": np.array([9, 9]), "env_step": np.array([2000, 2000]),
          "eval_return_mean": np.array([11.5, 22.5]), "eval_return_std": np.array([1.5, 2.5]),
          "eval_success": np.array([0.0, 0.5])}
    assert rows_from_eval(ev, SEEDS) == [
        {"seed": 5, "iteration": 9, "env_step": 2000, "return_mean": 11.5, "return_std": 1.5,
         "success_rate": 0.0},
        {"seed": 7, "iteration": 9, "env_step": 2000, "return_mean": 22.5, "return_std": 2.5,
         "success_rate": 0.5}]


def test_truncate_to_keeps_the_rows_before_the_cut_among_the_points_and_returns_the_rest(tmp_path):
    """Rows of iterations >= 3 go; of those before, the ones outside `among` are returned as
    dicts (the resume's dropped-evaluation note reads them); a torn last line is dropped too."""
    from experiments.runlog import EVAL_COLUMNS, CsvLog

    path = tmp_path / "eval.csv"
    rows = ["0,0,100,1.5,0.5,0.0", "0,1,200,2.5,0.5,0.0", "0,2,²,3.5,0.5,0.0",
            "0,3,400,4.5,0.5,0.0", "0,4,5"]  # a hand-edited env_step; a torn line
    path.write_text(",".join(EVAL_COLUMNS) + "\n" + "\n".join(rows))
    log = CsvLog(path, EVAL_COLUMNS)
    kept, left_out = log.truncate_to(3, among=[1])
    log.close()
    assert kept == 1
    assert path.read_text() == ",".join(EVAL_COLUMNS) + "\n0,1,200,2.5,0.5,0.0\n"
    assert left_out == [dict(zip(EVAL_COLUMNS, r.split(","))) for r in (rows[0], rows[2])]
