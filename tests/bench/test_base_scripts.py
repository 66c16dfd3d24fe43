"""The base-policy scripts' tables, from measurement files the test writes (no simulator: the
measurements themselves are ``bench probe-base``'s, tested in test_probe.py)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _rows(clean: float, drop: float) -> list[dict]:
    rows = [{"perturbation": "none", "size": 0.0, "success": clean, "episodes": 100}]
    rows += [{"perturbation": "noise", "size": s, "success": clean, "episodes": 100} for s in (0.01, 0.03, 0.1)]
    rows += [{"perturbation": "offset", "size": sign * s, "success": drop, "episodes": 100}
             for s in (0.01, 0.03, 0.1, 0.2, 0.3) for sign in (1, -1)]
    return rows


def test_the_robustness_table_and_figure_render_from_the_measurement_files(tmp_path):
    for label, clean in (("1.0M", 0.07), ("3.1M", 0.48)):
        for mode in ("eval", "dropout"):
            (tmp_path / f"probe_{label}_{mode}.json").write_text(json.dumps({"rows": _rows(clean, 0.0)}))
        (tmp_path / f"fresh_{label}.json").write_text(json.dumps(
            {"step": 500, "selection_success": clean, "selection_episodes": 100, "fresh_success": 0.5,
             "fresh_episodes": 100, "mode": "dropout"}))
    done = subprocess.run([sys.executable, "scripts/base_robustness.py", "--task", "adroit/Door", "--out",
                           str(tmp_path), "--render-only", "--labels", "1.0M,3.1M"],
                          cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-800:]
    table = (tmp_path / "table.md").read_text()
    assert "| 3.1M | 500 | 48% (100) | 50% (dropout) |" in table
    assert "| 3.1M | 48% | 48% | 48% | 48% | 0% |" in table  # clean, the three noise sizes, +0.01
    assert table.count("| 1.0M |") == 3 and (tmp_path / "robustness.png").stat().st_size > 10_000


def test_the_pinned_bases_table_reads_each_pin_and_its_probe_at_the_papers_alpha(tmp_path):
    door = tmp_path / "door"
    (door / "robustness").mkdir(parents=True)
    (door / "bet.json").write_text(json.dumps(
        {"task": "adroit/Door", "file": "bet.pt", "sha256": "ab" * 32, "label": "10.2M", "rollout_mode": "dropout",
         "steps": 5000, "batch_size": 2048, "best_step": 4500, "final_success": 0.74, "train_time_s": 7200,
         "cpu": "AMD EPYC"}))
    rows = _rows(0.7, 0.1)
    rows[2]["success"] = 0.66  # N(0, 0.03)
    (door / "robustness" / "probe_10.2M_dropout.json").write_text(json.dumps({"rows": rows}))
    done = subprocess.run([sys.executable, "scripts/pin_base.py", "table", str(tmp_path)], cwd=ROOT,
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-800:]
    line = next(x for x in done.stdout.splitlines() if x.startswith("| adroit/Door"))
    assert "| 9.2M (step 4500 of 5000) | 74% | 78% | 70% / 66% / 10%, 10% (100 ep.) | dropout |" in line
    assert "`abababababab`" in line and "2.0 h" in line


def test_the_selection_table_gives_each_checkpoints_samples_and_marks_the_best(tmp_path):
    (tmp_path / "config.json").write_text(json.dumps({"config": {"optim": {"batch_size": 2048}}}))
    (tmp_path / "evals.csv").write_text("step,wall_time,checkpoint,success_once,success_at_end,return,length,episodes\n"
                                        "250,1.0,step250.pt,0.04,0.04,0.04,298.5,100\n"
                                        "750,3.0,step750.pt,0.47,0.47,0.47,253.6,100\n"
                                        "1000,4.0,step1000.pt,0.37,0.37,0.37,264.7,100\n")
    done = subprocess.run([sys.executable, "scripts/pin_base.py", "selection", str(tmp_path / "evals.csv")], cwd=ROOT,
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert done.stdout.splitlines() == ["| step | 250 | 750 | 1,000 |", "|---|---|---|---|",
                                        "| samples | 0.5M | 1.5M | 2.0M |",
                                        "| selection success (100 ep.) | 4% | **47%** | 37% |"]
    (tmp_path / "config.json").unlink()  # a pinned base: the batch size from its pin record
    (tmp_path / "evals.csv").rename(tmp_path / "bet_evals.csv")
    (tmp_path / "bet.json").write_text(json.dumps({"batch_size": 256}))
    done = subprocess.run([sys.executable, "scripts/pin_base.py", "selection", str(tmp_path / "bet_evals.csv")],
                          cwd=ROOT, capture_output=True, text=True)
    assert done.stdout.splitlines()[2] == "| samples | 0.1M | 0.2M | 0.3M |"


def _eval_protocol_bias():
    import importlib.util

    spec = importlib.util.spec_from_file_location("eval_protocol_bias", ROOT / "scripts/eval_protocol_bias.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_first_finished_protocol_counts_the_episodes_that_end_first():
    first_finished_success = _eval_protocol_bias().first_finished_success
    # env 0 ends a success at 10 and 20 and a failure at 320; env 1 a failure at 300
    queues = [[(True, 10), (True, 10), (False, 300)], [(False, 300), (True, 10)]]
    assert first_finished_success(queues, 3) == 2 / 3
    assert first_finished_success(queues, 2) == 1.0
    # both envs end an episode at step 300: the loop counts both
    assert first_finished_success([[(True, 100), (False, 200)], [(False, 300)]], 2) == 1 / 3


def test_the_protocol_over_counts_short_successes_only_when_few_episodes_per_env_are_counted():
    import numpy as np

    estimates = _eval_protocol_bias().protocol_estimates
    success = np.array([True, False] * 50)
    length = np.where(success, 20, 300)
    # one episode of five envs: the first to finish is a success unless all five fail (1 - 0.5**5)
    assert estimates(success, length, envs=5, count=1, draws=4000).mean() == pytest.approx(1 - 0.5 ** 5, abs=0.02)
    # ten episodes per env: outcomes within an env do not depend on lengths; only the episodes still
    # running at the stop (long failures, more often) are left out, a few points even at 15x lengths
    assert 0.51 < estimates(success, length, envs=10, count=100, draws=2000).mean() < 0.56
