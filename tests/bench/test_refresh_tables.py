"""scripts/refresh_study_tables.py: a growing study's README tables rewritten from its runs."""

import subprocess
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
from synthetic_results import write_run  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


def test_a_readme_table_is_rewritten_from_the_done_runs_on_its_own_columns_and_the_rest_stays(tmp_path):
    steps = np.array([0, 100, 200])
    for seed, final in enumerate([0.8, 0.6]):
        write_run(tmp_path / "adroit/Pen/policy_decorator/mlp" / f"seed={seed}", "adroit/Pen", "policy_decorator",
                  seed, np.array([0.5, 0.4, final]), steps)
    write_run(tmp_path / "adroit/Pen/residual_rl/mlp/seed=0", "adroit/Pen", "residual_rl", 0,
              np.array([0.5, 0.1, 0.2]), steps)
    write_run(tmp_path / "adroit/Pen/residual_rl/mlp/seed=1", "adroit/Pen", "residual_rl", 1,
              np.array([0.5, 0.1, 0.9]), steps[:2], status="running")  # not done: left out
    prose = ["# a study", "", "Policy Decorator is ahead.", ""]
    other = ["| x | y |", "|---|---|", "| 1 | 2 |"]
    stale = ["| method | n | base -> final ± sd |", "|---|---|---|", "| policy_decorator | 1 | 0.50 -> 0.80 |"]
    runs = ["| group | runs | commit recorded in run.json, base weights (seeds) |", "|---|---|---|", "| old | 1 | x |"]
    (tmp_path / "README.md").write_text("\n".join(prose + stale + [""] + other + [""] + runs) + "\n")
    subprocess.run([sys.executable, str(ROOT / "scripts/refresh_study_tables.py"), str(tmp_path), "--runs-table"],
                   check=True, cwd=ROOT)
    lines = (tmp_path / "README.md").read_text().splitlines()
    assert lines[:4] == prose
    assert lines[4:8] == ["| method | n | base -> final ± sd |", "|---|---|---|",  # sample sd: ddof 1; none of one seed
                          "| policy_decorator | 2 | 0.50 -> 0.70 ± 0.14 |", "| residual_rl | 1 | 0.50 -> 0.20 |"]
    assert lines[9:12] == other  # a table bench does not print stays as it is
    assert lines[13:] == [
        "| group | runs | commit recorded in run.json, base weights (seeds) | success by seed, step 0 -> final |",
        "|---|---|---|---|",
        "| policy_decorator (mlp) | 2 | ?, B1 (seeds 0, 1) | 0: 0.50 -> 0.80; 1: 0.50 -> 0.60 |",
        "| residual_rl (mlp) | 1 | ?, B1 (seeds 0) | 0: 0.50 -> 0.20 |"]


def test_the_last_three_tables_and_the_per_seed_block_are_refreshed_beside_the_final_ones(tmp_path):
    steps = np.array([0, 100, 200, 300])
    for seed, curve in enumerate([[0.5, 0.6, 0.7, 0.8], [0.5, 0.2, 0.4, 0.9]]):
        write_run(tmp_path / "adroit/Pen/policy_decorator/mlp" / f"seed={seed}", "adroit/Pen", "policy_decorator",
                  seed, np.array(curve), steps)
    final = ["| method | n | base -> final ± sd |", "|---|---|---|", "| x | 1 | stale |"]
    last = ["| method | n | base -> mean of last 3 ± sd |", "|---|---|---|", "| x | 1 | stale |"]
    seeds = ["Per seed (`python scripts/study_seeds.py results/x`):", "", "```", "stale", "```"]
    (tmp_path / "README.md").write_text("\n".join(final + [""] + last + [""] + seeds) + "\n")
    subprocess.run([sys.executable, str(ROOT / "scripts/refresh_study_tables.py"), str(tmp_path), "--last", "3"],
                   check=True, cwd=ROOT)
    lines = (tmp_path / "README.md").read_text().splitlines()
    assert lines[2] == "| policy_decorator | 2 | 0.50 -> 0.85 ± 0.07 |"  # finals 0.8 and 0.9
    assert lines[6] == "| policy_decorator | 2 | 0.50 -> 0.60 ± 0.14 |"  # last three: 0.7 and 0.5
    assert lines[8:] == seeds[:3] + ["policy_decorator (mlp) seed=0: 0k 0.50, 100 0.60, 200 0.70, 300 0.80",
                                     "policy_decorator (mlp) seed=1: 0k 0.50, 100 0.20, 200 0.40, 300 0.90", "```"]


def test_the_per_seed_lines_give_each_runs_mean_of_its_last_evaluations_when_asked(tmp_path):
    steps = np.array([0, 100, 200, 300])
    for seed, curve in enumerate([[0.5, 0.6, 0.7, 0.8], [0.5, 0.2, 0.4, 0.9]]):
        write_run(tmp_path / "adroit/Pen/policy_decorator/mlp" / f"seed={seed}", "adroit/Pen", "policy_decorator",
                  seed, np.array(curve), steps)
    out = subprocess.run([sys.executable, "scripts/study_seeds.py", str(tmp_path), "--last", "3"],
                         capture_output=True, text=True, check=True, cwd=ROOT).stdout
    assert out.splitlines() == ["policy_decorator (mlp) seed=0: mean of the last 3 0.70",
                                "policy_decorator (mlp) seed=1: mean of the last 3 0.50"]
    refused = subprocess.run([sys.executable, "scripts/study_seeds.py", str(tmp_path), "--last", "0"],
                             capture_output=True, text=True, cwd=ROOT)
    assert refused.returncode == 2 and "--last must be >= 1" in refused.stderr
