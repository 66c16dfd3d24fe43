"""Fault injection at the writes of a run and of the base store (``BENCH_FAULT``, read by
``bench.rundir.atomic_write``, through which every file of both goes): the K-th write fails with
ENOSPC, or the process is killed (as by kill -9) just before it. Each time nothing is reported
done, the error is one line, and rerunning the same command ends with exactly the numbers of an
uninterrupted run."""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.methods.test_online import TINY, tiny_base
from tests.methods.test_train_base import TINY as BASE_TINY

pytestmark = pytest.mark.slow
TIMING = ("sps", "wall_time")


def _bench(*args, fault=None, data=None):
    env = dict(os.environ)
    env.pop("BENCH_FAULT", None)
    if fault:
        env["BENCH_FAULT"] = fault
    if data:
        env["BENCH_DATA"] = str(data)
    return subprocess.run([sys.executable, "-m", "bench.cli", *args], capture_output=True, text=True, env=env)


def _numbers(run_dir):
    """eval.csv and train.csv without the columns and keys that time the machine."""
    with open(run_dir / "eval.csv") as f:
        evals = [{k: v for k, v in row.items() if k != "wall_time"} for row in csv.DictReader(f)]
    with open(run_dir / "train.csv") as f:
        train = [(r["env_step"], r["key"], r["value"]) for r in csv.DictReader(f)
                 if r["key"] not in TIMING and not r["key"].endswith("_seconds")]
    return evals, train


def _writes(stderr: str) -> int:
    return int(next(line for line in stderr.splitlines() if line.startswith("bench: writes: ")).split()[-1])


@pytest.fixture(scope="module")
def online(tmp_path_factory):
    """The tiny run's command, its uninterrupted numbers and how many writes it makes."""
    root = tmp_path_factory.mktemp("faults")
    sets = [arg for item in TINY for arg in ("--set", item)]
    args = ["train", "adroit/Door", "--method", "policy_decorator", "--base", "mlp", "--base-ckpt",
            str(tiny_base(root)), "--steps", "1200", *sets]
    clean = root / "clean"
    done = _bench(*args, "--out", str(clean), fault="count:0")
    assert done.returncode == 0, done.stderr[-1500:]
    return root, args, _numbers(clean), _writes(done.stderr)


# where in the run's sequence of writes (the first, a few in, the middle, the last three: the
# final checkpoint, run.json's status, DONE); each also with a kill instead
POINTS = {"first": lambda n: 1, "third": lambda n: 3, "middle": lambda n: n // 2, "third_last": lambda n: n - 2,
          "next_to_last": lambda n: n - 1, "last": lambda n: n}


@pytest.mark.parametrize("kind", ["enospc", "kill"])
@pytest.mark.parametrize("point", list(POINTS))
def test_a_failed_or_killed_write_of_a_run_loses_nothing_and_the_rerun_matches(online, point, kind):
    root, args, clean, writes = online
    assert writes > 10
    fault = f"{kind}:{POINTS[point](writes)}"
    out = root / f"{kind}_{point}"
    broken = _bench(*args, "--out", str(out), fault=fault)
    if fault.startswith("kill"):
        assert broken.returncode == 137
    else:
        errors = [line for line in broken.stderr.splitlines() if line.startswith("bench: error:")]
        assert broken.returncode == 1 and len(errors) == 1 and "No space left on device" in errors[0], broken.stderr
        assert "Traceback" not in broken.stderr
    assert not (out / "DONE").exists()
    for name in ("run.json", "config.json", "eval.csv", "train.csv"):  # whatever was written is whole
        path = out / name
        if path.exists() and name.endswith(".json"):
            json.loads(path.read_text())
    assert not list(out.glob(".*.tmp")) or fault.startswith("kill")  # only a killed writer leaves its temporary
    again = _bench(*args, "--out", str(out))
    assert again.returncode == 0, again.stderr[-1500:]
    assert (out / "DONE").exists() and _numbers(out) == clean


def test_a_partial_run_without_its_checkpoint_starts_over_without_its_first_starts_rows(online):
    """A partial run committed to git comes without its checkpoint (git ignores them): the rerun
    starts over, and the first start's rows do not stand as its progress while it does."""
    root, args, clean, writes = online
    out = root / "no_checkpoint"
    assert _bench(*args, "--out", str(out), fault=f"kill:{writes // 2}").returncode == 137
    assert (out / "train.csv").exists() and (out / "checkpoints").is_dir()
    shutil.rmtree(out / "checkpoints")
    # killed at its third write: config.json and run.json written, nothing of the new start's metrics yet
    assert _bench(*args, "--out", str(out), fault="kill:3").returncode == 137
    assert not (out / "train.csv").exists()
    assert json.loads((out / "run.json").read_text())["repairs"][-1]["action"] == "started over"
    again = _bench(*args, "--out", str(out))
    assert again.returncode == 0, again.stderr[-1500:]
    assert (out / "DONE").exists() and _numbers(out) == clean


@pytest.mark.parametrize("fault", ["enospc:1", "enospc:3", "kill:2", "kill:5"])
def test_a_failed_or_killed_write_of_the_base_store_is_retrained_to_the_same_base(tmp_path, fault):
    from tests.conftest import write_flat_npz

    demos = tmp_path / "door.npz"
    write_flat_npz(demos, 39, 28, [40, 30, 50])
    args = ["train-base", "adroit/Door", "--arch", "mlp", "--demos", str(demos), "--json", *BASE_TINY]
    clean = _bench(*args, data=tmp_path / "clean")
    assert clean.returncode == 0, clean.stderr[-1500:]
    broken = _bench(*args, data=tmp_path / "broken", fault=fault)
    assert broken.returncode == (137 if fault.startswith("kill") else 1), broken.stderr[-1500:]
    store = tmp_path / "broken" / "base" / "adroit" / "Door" / "mlp"
    assert not any((d / "result.json").exists() for d in store.iterdir() if not d.name.endswith((".partial", ".lock")))
    again = _bench(*args, data=tmp_path / "broken")
    assert again.returncode == 0, again.stderr[-1500:]
    first, second = json.loads(clean.stdout), json.loads(again.stdout)
    assert not second["cached"] and second["final_success"] == first["final_success"]
    assert [e["success_once"] for e in json.loads(open(second["run_dir"] + "/result.json").read())["evals"]] == \
        [e["success_once"] for e in json.loads(open(first["run_dir"] + "/result.json").read())["evals"]]
    assert not (store / (os.path.basename(second["run_dir"]) + ".partial")).exists()


# a tiny BeT long enough for three resume states (every RESUME_EVERY = 100 steps), with the quick
# profile's warm-up and cosine schedule and dropout, so every piece of resume state matters
BET_LONG = ["--arch", "bet", "--set", "model.layers=1", "--set", "model.context=3", "--set", "optim.steps=300",
            "--set", "eval.every=100", "--set", "eval.episodes=2", "--set", "eval.final_episodes=2",
            "--set", "eval.envs=2"]


def _base_numbers(run_dir):
    """A base run's numbers: every checkpoint's weights, the selection evaluations, the losses."""
    import torch

    result = json.loads((run_dir / "result.json").read_text())
    weights = {p.name: torch.load(p, weights_only=True)["state_dict"] for p in sorted((run_dir / "checkpoints").glob("*.pt"))}
    with open(run_dir / "train_log.csv") as f:
        losses = [(row["step"], row["loss"], row["lr"]) for row in csv.DictReader(f)]
    evals = [(e["step"], e["success_once"]) for e in result["evals"]]
    return weights, evals, losses, (result["best_step"], result["final_success"])


def _same(a, b) -> bool:
    import torch

    weights_a, *rest_a = a
    weights_b, *rest_b = b
    return rest_a == rest_b and weights_a.keys() == weights_b.keys() and all(
        weights_a[n].keys() == weights_b[n].keys() and all(torch.equal(weights_a[n][k], weights_b[n][k])
                                                           for k in weights_a[n]) for n in weights_a)


@pytest.fixture(scope="module")
def base_clean(tmp_path_factory):
    from tests.conftest import write_flat_npz

    root = tmp_path_factory.mktemp("base_resume")
    demos = root / "door.npz"
    write_flat_npz(demos, 39, 28, [40, 30, 50])
    args = ["train-base", "adroit/Door", "--demos", str(demos), "--json", "--threads", "1", *BET_LONG]
    clean = _bench(*args, data=root / "clean", fault="count:0")
    assert clean.returncode == 0, clean.stderr[-1500:]
    return root, args, _base_numbers(Path(json.loads(clean.stdout)["run_dir"])), _writes(clean.stderr)


@pytest.mark.parametrize("point", [0.4, 0.75, 0.97])
def test_base_training_killed_mid_run_resumes_to_the_weights_of_an_uninterrupted_run(base_clean, point):
    root, args, clean, writes = base_clean
    data = root / f"killed{point}"
    assert _bench(*args, data=data, fault=f"kill:{int(writes * point)}").returncode == 137
    partial = next((data / "base" / "adroit" / "Door" / "bet").glob("*.partial"))
    resumed_at = torch_load_step(partial / "resume.pt") + 1
    again = _bench(*args, data=data)
    assert again.returncode == 0, again.stderr[-1500:]
    assert f"resuming at step {resumed_at} of 300" in again.stderr and resumed_at > 1
    run_dir = Path(json.loads(again.stdout)["run_dir"])
    assert _same(_base_numbers(run_dir), clean)
    assert not partial.exists() and not (run_dir / "resume.pt").exists()


def test_a_partial_base_run_carried_to_another_machine_resumes_there(base_clean, tmp_path):
    root, args, clean, writes = base_clean
    here = tmp_path / "here"
    assert _bench(*args, data=here, fault=f"kill:{writes // 2}").returncode == 137
    partial = next((here / "base" / "adroit" / "Door" / "bet").glob("*.partial"))
    carried = shutil.copytree(partial, tmp_path / "carried")  # as committed to git and checked out elsewhere
    other = _bench(*args, "--seed", "1", "--resume-from", str(carried), data=tmp_path / "there")
    assert other.returncode == 2 and "but this command trains base" in other.stderr
    assert len(other.stderr.strip().splitlines()) == 1
    there = _bench(*args, "--resume-from", str(carried), data=tmp_path / "there")
    assert there.returncode == 0, there.stderr[-1500:]
    assert "resuming at step" in there.stderr
    assert _same(_base_numbers(Path(json.loads(there.stdout)["run_dir"])), clean)


def torch_load_step(path) -> int:
    import torch

    return int(torch.load(path, weights_only=True)["step"])
