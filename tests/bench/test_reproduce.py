"""bench reproduce: a finished run rerun from its own records, compared row by row."""

from __future__ import annotations

import csv
import shutil
import subprocess
import sys

import pytest

from bench import rundir
from bench.reproduce import render, reproduce
from bench.training import train_online
from tasks.errors import BenchError
from tests.methods.test_online import DOOR, TINY, tiny_base


def _edit_eval(run_dir, step: int, column: str, value: str) -> None:
    path = run_dir / rundir.EVALS
    with open(path) as f:
        rows = list(csv.DictReader(f))
    for row in rows:
        if int(row["env_step"]) == step:
            row[column] = value
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def test_a_finished_run_reproduces_to_the_digit_gives_back_its_checkpoints_and_a_changed_number_is_found(tmp_path):
    run_dir = tmp_path / "stored"
    train_online(DOOR, "policy_decorator", "mlp", steps=1200, overrides=[*TINY, "method.H=1000"], out=run_dir,
                 base_checkpoint=tiny_base(tmp_path), progress=False)
    shutil.rmtree(run_dir / "checkpoints")  # as a committed run is: no checkpoints in git
    result = reproduce(run_dir, keep_checkpoints=True, progress=False)
    assert result.difference is None and not result.warnings
    assert result.evals == 3 and result.train_rows > 20  # steps 0, 600, 1200; losses, entropy, ...
    assert result.kept_checkpoints and (run_dir / rundir.CHECKPOINT).exists()
    assert "reproduced, 3 evaluations" in render(result)

    _edit_eval(run_dir, 600, "success_once", "0.123")  # a number the run did not give
    changed = reproduce(run_dir, steps=600, progress=False)
    assert changed.evals == 2 and changed.difference.startswith("evaluation at env step 600: success_once")
    assert "(stored 0.123)" in changed.difference and "the rerun differs" in render(changed)
    with pytest.raises(BenchError, match="needs the whole run"):
        reproduce(run_dir, steps=600, keep_checkpoints=True)
    with pytest.raises(BenchError, match="between 1 and the run's 1,200"):
        reproduce(run_dir, steps=5000)


def test_the_cli_refuses_an_unfinished_run_in_one_line(tmp_path):
    run_dir = tmp_path / "run"
    rundir.write_json(run_dir / rundir.INFO, {"task": DOOR, "method": "policy_decorator", "seed": 0,
                                              "status": "running"})
    out = subprocess.run([sys.executable, "-m", "bench.cli", "reproduce", str(run_dir)], capture_output=True, text=True)
    assert out.returncode == 2 and "not a finished run" in out.stderr and "Traceback" not in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


def test_a_rerun_shorter_than_the_log_interval_compares_what_both_runs_have(tmp_path):
    run_dir = tmp_path / "stored"
    train_online(DOOR, "sac", steps=400, overrides=TINY, out=run_dir, progress=False)
    assert (run_dir / rundir.TRAIN).exists()  # 400 env steps: rows at 200 and 400
    result = reproduce(run_dir, steps=1, progress=False)  # its rerun logs no row (engine.log_every=200): no train.csv
    assert result.difference is None and (result.evals, result.train_rows) == (1, 0)
