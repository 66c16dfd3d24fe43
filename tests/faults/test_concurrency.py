"""Four processes on one results directory and one base cache: every run ends done exactly once
(never started twice), and one base is trained once for all of them (real runs, tiny budgets)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from tests.conftest import write_flat_npz

pytestmark = pytest.mark.slow
TINY = ["sac.hidden=[32,32]", "sac.batch_size=32", "sac.learning_starts=100", "sac.training_freq=16",
        "engine.num_envs=2", "engine.eval_envs=2", "engine.eval_episodes=2", "engine.eval_every=300",
        "engine.checkpoint_every=300", "engine.log_every=300", "engine.threads=1"]
BASE = ["optim.steps=40", "eval.every=20", "eval.episodes=2", "eval.final_episodes=2", "eval.envs=2"]


def test_four_sweeps_on_one_directory_and_one_base_cache_finish_every_run_once(tmp_path):
    demos = tmp_path / "door.npz"
    write_flat_npz(demos, 39, 28, [40, 30, 50])
    env = dict(os.environ, BENCH_DATA=str(tmp_path / "data"))
    sets = [arg for item in TINY for arg in ("--set", item)]
    base_sets = [arg for item in BASE for arg in ("--set", item)]
    out = tmp_path / "sweep"
    command = [sys.executable, "-m", "bench.cli", "run", "--methods", "policy_decorator,base", "--tasks", "adroit/Door",
               "--base", "mlp", "--seeds", "2", "--steps", "300", "--demos", f"adroit/Door={demos}", "--jobs", "1",
               "--out", str(out), *sets]
    # each sweep first trains (or waits for) the same base through the store
    trainers = [subprocess.Popen([sys.executable, "-m", "bench.cli", "train-base", "adroit/Door", "--arch", "mlp",
                                  "--demos", str(demos), "--json", *base_sets], env=env, stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE, text=True) for _ in range(4)]
    results = [p.communicate(timeout=900) for p in trainers]
    assert [p.returncode for p in trainers] == [0] * 4, [err[-400:] for _, err in results]
    bases = [json.loads(stdout) for stdout, _ in results]
    assert len({b["checkpoint"] for b in bases}) == 1 and sum(not b["cached"] for b in bases) == 1
    sweeps = [subprocess.Popen([*command, "--base-ckpt", f"adroit/Door={bases[0]['checkpoint']}"], env=env,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(4)]
    outs = [p.communicate(timeout=1200) for p in sweeps]
    assert [p.returncode for p in sweeps] == [0] * 4, [err[-600:] for _, err in outs]
    runs = sorted(out.glob("adroit/Door/*/*/seed=*"))
    assert len(runs) == 4
    for run in runs:
        info = json.loads((run / "run.json").read_text())
        assert (run / "DONE").exists() and info["status"] == "done"
        assert info["resumes"] == 0  # started once, never a second time by another sweep
