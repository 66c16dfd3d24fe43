"""Engine changes keep the committed study's numbers: the start of a stored Policy Decorator run
(results/pen_comparison), replayed from its own config.json and base checkpoint, logs exactly
the rows the stored run logged. Floats depend on the CPU, so the replay runs only on the CPU
model and torch build that produced the run, with its base checkpoint on disk; elsewhere it
says why it is skipped."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

from bench.training import cpu_model, stored_overrides

ROOT = Path(__file__).resolve().parents[2]
STORED = ROOT / "results" / "pen_comparison" / "adroit" / "Pen" / "policy_decorator" / "mlp" / "seed=0"
REPLAY_STEPS = 4000  # two training-log rows, the first 2000 with updates


def _rows(path: Path, upto: int) -> list[tuple]:
    """The training log's rows up to env step ``upto``, without the ones that time the machine."""
    with open(path) as f:
        return [(r["env_step"], r["key"], r["value"]) for r in csv.DictReader(f)
                if int(r["env_step"]) <= upto and r["key"] != "sps" and not r["key"].endswith("_seconds")]


@pytest.mark.slow
def test_the_start_of_a_stored_policy_decorator_run_replays_exactly(tmp_path):
    if not (STORED / "DONE").exists():
        pytest.skip(f"no finished stored run at {STORED}")
    run = json.loads((STORED / "run.json").read_text())
    config = json.loads((STORED / "config.json").read_text())["config"]
    checkpoint = Path(run["base_policy"]["checkpoint"])
    provenance = run["provenance"]
    import torch

    if provenance["cpu"] != cpu_model() or provenance["packages"]["torch"] != torch.__version__:
        pytest.skip(f"the stored run's floats are {provenance['cpu']} / torch {provenance['packages']['torch']}'s; "
                    f"this is {cpu_model()} / torch {torch.__version__}")
    if not checkpoint.exists():
        pytest.skip(f"the stored run's base checkpoint is not on this machine: {checkpoint}")
    command = [sys.executable, "-m", "bench.cli", "train", config["task"], "--method", config["method_name"],
               "--base", config["base"], "--base-ckpt", str(checkpoint), "--seed", str(config["seed"]),
               "--profile", run["profile"], "--steps", str(REPLAY_STEPS), "--out", str(tmp_path / "replay"),
               *[arg for item in stored_overrides(config, skip=("engine.total_steps",)) for arg in ("--set", item)]]
    done = subprocess.run(command, capture_output=True, text=True, cwd=ROOT)
    assert done.returncode == 0, done.stderr[-2000:]
    stored = _rows(STORED / "train.csv", REPLAY_STEPS)
    assert len(stored) > 10 and _rows(tmp_path / "replay" / "train.csv", REPLAY_STEPS) == stored
    with open(STORED / "eval.csv") as f:
        stored_step0 = next(csv.DictReader(f))
    with open(tmp_path / "replay" / "eval.csv") as f:
        replayed_step0 = next(csv.DictReader(f))
    assert {k: replayed_step0[k] for k in ("success_once", "return", "length")} == \
        {k: stored_step0[k] for k in ("success_once", "return", "length")}
