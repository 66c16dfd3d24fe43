"""The SLURM path end to end on a real one-node cluster (``scripts/slurm_local.sh``; CI starts it).

A small sweep goes through submitit as a job array; one job is requeued mid-run with
``scontrol requeue`` and must resume from its checkpoint and finish with the metrics of an
uninterrupted local run of the same spec.
"""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

TINY = ["sac.hidden=[32,32]", "sac.batch_size=64", "sac.learning_starts=200", "sac.training_freq=16",
        "engine.num_envs=2", "engine.eval_envs=2", "engine.eval_episodes=2", "engine.eval_every=1000",
        "engine.checkpoint_every=500", "engine.log_every=500"]


def _cluster_up() -> bool:
    if shutil.which("sinfo") is None:
        return False
    out = subprocess.run(["sinfo", "-h", "-o", "%T"], capture_output=True, text=True)
    return out.returncode == 0 and any(s in out.stdout for s in ("idle", "mix", "alloc"))


pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("slurm"),  # one after another: one small cluster
              pytest.mark.skipif(not _cluster_up(), reason="no SLURM cluster (start one: scripts/slurm_local.sh)")]


def _bench(*args, **kwargs):
    return subprocess.run([sys.executable, "-m", "bench.cli", *args], capture_output=True, text=True, **kwargs)


def _evals(run_dir):
    with open(run_dir / "eval.csv") as f:
        return [{k: v for k, v in r.items() if k != "wall_time"} for r in csv.DictReader(f)]


def test_sweep_through_slurm_with_a_requeued_job(tmp_path):
    out = tmp_path / "sweep"
    sets = [x for o in TINY for x in ("--set", o)]
    head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                          cwd=Path(__file__).parent).stdout.strip()
    submitted = _bench("run", "--methods", "sac", "--tasks", "adroit/Door", "--seeds", "2", "--steps", "3000",
                       *sets, "--executor", "slurm", "--cpus-per-run", "1", "--mem-gb", "2", "--time-min", "10",
                       "--out", str(out), "--json", timeout=120)
    assert submitted.returncode == 0, submitted.stderr
    ids = json.loads(submitted.stdout)["submitted"]
    assert len(ids) == 2
    victim = out / "adroit/Door/sac/nobase/seed=1"
    deadline = time.time() + 240
    while not (victim / "checkpoints" / "last.pt").exists():
        assert time.time() < deadline, "the job never wrote a checkpoint"
        time.sleep(0.2)
    assert not (victim / "DONE").exists(), "finished before it could be requeued"
    requeue = subprocess.run(["scontrol", "requeue", ids[1]], capture_output=True, text=True)
    assert requeue.returncode == 0, requeue.stderr
    # read from squeue: the requeued job is held by SLURM (the other may be done by now)
    counts = json.loads(_bench("status", str(out), "--json").stdout)["counts"]
    assert set(counts) <= {"queued", "running", "done"} and sum(counts.values()) == 2, counts
    assert counts.get("queued", 0) + counts.get("running", 0) >= 1, counts
    time.sleep(2)  # a requeued job waits ~2 min before it is eligible again; let it start now
    subprocess.run(["scontrol", "update", f"jobid={ids[1]}", "StartTime=now"], capture_output=True)
    deadline = time.time() + 420
    while not all((out / f"adroit/Door/sac/nobase/seed={s}" / "DONE").exists() for s in (0, 1)):
        assert time.time() < deadline, _bench("status", str(out)).stdout
        time.sleep(1)
    info = json.loads((victim / "run.json").read_text())
    assert info["status"] == "done" and info["resumes"] >= 1
    # jobs run the code frozen at submission, and record it and their job id
    code = Path(info["provenance"]["code_snapshot"])
    assert code.parent == (out / ".submitit" / "code").resolve() and (code / "bench" / "cli.py").exists()
    assert info["provenance"]["git_commit"] == (head or None)  # the commit at submission
    assert info["provenance"]["slurm_array_job_id"] == ids[1].split("_")[0]
    status = _bench("status", str(out), "--json")
    assert json.loads(status.stdout)["counts"] == {"done": 2}
    # the requeued run equals an uninterrupted local run of the same spec
    local = _bench("train", "adroit/Door", "--method", "sac", "--seed", "1", "--steps", "3000", *sets,
                   "--out", str(tmp_path / "local"), "--json", timeout=900)
    assert local.returncode == 0, local.stderr
    assert _evals(victim) == _evals(tmp_path / "local")


def test_wait_blocks_until_the_runs_finish(tmp_path):
    out = tmp_path / "sweep"
    sets = [x for o in TINY for x in ("--set", o)]
    done = _bench("run", "--methods", "sac", "--tasks", "adroit/Door", "--seeds", "1", "--steps", "1000", *sets,
                  "--executor", "slurm", "--cpus-per-run", "1", "--mem-gb", "2", "--time-min", "10", "--wait",
                  "--out", str(out), timeout=600)
    assert done.returncode == 0, done.stderr
    assert (out / "adroit/Door/sac/nobase/seed=0" / "DONE").exists()  # finished before --wait returned
    assert "[sweep] 1 done" in done.stderr and "sacct" not in done.stderr
