"""``engine.eval_worker``: evaluations in a forked copy of the run while training goes on, with
the numbers of evaluations in the run (every method that allows it, on stochastic bases too,
whose evaluation RNG must come back from the fork), and the refusals."""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
import torch

from bench.rundir import RunFiles
from bench.training import resolve
from methods import engine as engine_module
from methods.engine import EngineConfig
from methods.forked import ForkedWorker
from tasks.errors import BenchError
from tests.methods.test_device import CASES
from tests.methods.test_online import (
    DOOR,
    TINY,
    _bench,
    _comparable,
    _logged_step,
    engine_for,
    read_csv,
    tiny_base,
)
from tests.methods.test_rlpd import record_door

# one method of each evaluation path: a residual on a deterministic and on a stochastic base
# (whose evaluation RNG must come back from the fork), the fine-tuned base (as RLPD, Cal-QL and
# ROT evaluate), FISH's VINN on a BeT base, DIPO's own sampler, PPO; and a ManiSkill task
# (SAPIEN's simulator in the fork)
WORKER_CASES = {name: CASES[name] for name in ("policy_decorator", "sac_finetune", "fish", "dipo",
                                                "policy_decorator+ppo")}
WORKER_CASES["policy_decorator+diffusion"] = ({"arch": "diffusion", **CASES["dipo"][0]}, False)
WORKER_CASES["policy_decorator+stackcube"] = ({"task": "maniskill/StackCube"}, False)
# the evaluation envs in their own worker processes, which the forked worker drives
WORKER_CASES["policy_decorator+env_workers"] = ({"overrides": ["engine.env_workers=2"]}, False)


def _timing(key) -> bool:
    return isinstance(key, str) and (key in ("sps", "wall_time", "wall", "seconds") or key.endswith("_seconds"))


def _assert_same(a, b, where="checkpoint"):
    """Equal to the bit, timing left out."""
    if isinstance(a, dict):
        assert a.keys() == b.keys(), where
        if _timing(a.get("key")):  # a training-log row of a timing value
            return
        for key in a:
            if not _timing(key):
                _assert_same(a[key], b[key], f"{where}.{key}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_same(x, y, f"{where}[{i}]")
    elif isinstance(a, torch.Tensor):
        assert torch.equal(a, b), where
    else:
        assert a == b, where


def _seeing(log: Path):
    """``methods.engine.evaluate`` that also appends a digest of every observation its policy
    saw to ``log`` (from whichever process evaluates: a forked worker inherits the patch). The
    observations show a simulator that drifts where success rates do not."""
    real = engine_module.evaluate

    def evaluate(env, act, on_reset, episodes, seed):
        digest = hashlib.sha256()

        def act_seeing(obs):
            digest.update(obs.numpy().tobytes())
            return act(obs)

        result = real(env, act_seeing, on_reset, episodes, seed)
        with open(log, "a") as f:
            f.write(digest.hexdigest() + "\n")
        return result
    return evaluate


def _run(tmp_path, name, worker: bool, monkeypatch):
    monkeypatch.setattr(engine_module, "evaluate", _seeing(tmp_path / "observations"))
    kwargs, needs_demos = WORKER_CASES[name]
    kwargs = dict(kwargs)
    overrides = [*kwargs.pop("overrides", []), "sac.learning_starts=100", "sac.batch_size=16",
                 "engine.eval_every=200", "engine.checkpoint_every=200",  # a renewal of the eval envs between evaluations
                 f"engine.eval_worker={worker}"]
    method = name.split("+")[0]
    engine = engine_for(tmp_path, method, overrides, steps=400, demos=record_door()[0] if needs_demos else None,
                        **kwargs)
    try:
        engine.run()
    finally:
        engine.close()
    run = RunFiles(tmp_path / "run")
    evals = [{k: v for k, v in r.items() if k != "wall_time"} for r in read_csv(tmp_path / "run" / "eval.csv")]
    return run.load_checkpoint(), evals, (tmp_path / "observations").read_text().split()


@pytest.mark.slow
@pytest.mark.parametrize("name", list(WORKER_CASES))
def test_forked_evaluations_give_the_in_process_numbers(name, tmp_path, monkeypatch):
    in_process, evals, seen = _run(tmp_path / "here", name, False, monkeypatch)
    forked, forked_evals, forked_seen = _run(tmp_path / "forked", name, True, monkeypatch)
    assert [int(r["env_step"]) for r in forked_evals] == [0, 200, 400]  # every row, in order
    assert forked_evals == evals
    assert len(seen) == 3 and forked_seen == seen  # every evaluation saw the same observations
    _assert_same(in_process, forked)  # weights, optimisers, RNGs, the evaluation base's state, the logs


def _handle(request):
    kind, value = request
    if kind == "sleep":
        time.sleep(value)
        return os.getpid()
    if kind == "count":  # the child keeps its state from one request to the next
        _handle.calls = getattr(_handle, "calls", 0) + 1
        return _handle.calls
    if kind == "echo":
        return value
    if kind == "exit":
        os._exit(value)
    raise KeyError(value)


def test_the_worker_runs_beside_the_parent_in_order_and_its_errors_come_back():
    worker = ForkedWorker(_handle)
    try:
        start = time.perf_counter()
        worker.submit(("sleep", 0.5))
        assert not worker.done() and time.perf_counter() - start < 0.3  # the parent went on
        for _ in range(3):
            worker.submit(("count", None))
        assert worker.reply() not in (None, os.getpid())
        assert [worker.reply() for _ in range(3)] == [1, 2, 3] and not worker.pending
        assert getattr(_handle, "calls", 0) == 0  # the parent's own state is untouched
        # requests and replies far larger than a socket's buffer, sent while the child is busy:
        # the parent does not block (nor deadlock against the child's reply)
        big = [bytes([i]) * 8_000_000 for i in range(3)]
        start = time.perf_counter()
        worker.submit(("sleep", 0.5))
        for payload in big:
            worker.submit(("echo", payload))
        assert time.perf_counter() - start < 0.4
        worker.reply()
        assert [worker.reply() for _ in big] == big
        worker.submit(("fail", "no such env"))
        with pytest.raises(RuntimeError, match="KeyError: 'no such env'"):
            worker.reply()
        worker.submit(("count", None))
        assert worker.reply() == 4  # an error leaves the worker serving
        worker.submit(("exit", 3))
        with pytest.raises(RuntimeError, match="died .exit code 3"):
            worker.reply()
    finally:
        worker.close()


@pytest.mark.parametrize("setting, message", [
    ({"threads": 2}, "needs engine.threads=1"),
    ({"threads": None}, "needs engine.threads=1"),
    ({"threads": 1, "sim_backend": "cpu_batched"}, "sim_backend=cpu"),
])
def test_eval_worker_refuses_what_does_not_survive_a_fork(setting, message):
    assert message in EngineConfig(total_steps=100, eval_worker=True, **setting).eval_worker_refusal()
    assert EngineConfig(total_steps=100, threads=1, eval_worker=True).eval_worker_refusal() is None
    sets = [f"engine.{key}={value}" for key, value in setting.items() if value is not None]
    with pytest.raises(BenchError, match=message):  # before any work, whatever the --set order
        resolve(DOOR, "policy_decorator", "mlp", overrides=["engine.eval_worker=True", *sets])


def test_a_method_whose_evaluations_steer_training_refuses_the_eval_worker():
    with pytest.raises(BenchError, match="jsrl's evaluations steer its training"):
        resolve(DOOR, "jsrl", "mlp", overrides=["engine.threads=1", "engine.eval_worker=True"])
    with pytest.raises(BenchError, match="obs_mode=state"):
        resolve(DOOR, "policy_decorator", "mlp", overrides=["engine.threads=1", "engine.eval_worker=True",
                                                           "obs_mode=rgb"])


def _living(group: int) -> list[int]:
    """The processes of a process group that are not zombies."""
    alive = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == group and fields[0] != "Z":
            alive.append(int(stat.parent.name))
    return alive


@pytest.mark.slow
@pytest.mark.parametrize("env_workers", [0, 1])
def test_a_killed_run_takes_its_worker_along_and_resumes_to_the_in_process_numbers(env_workers, tmp_path):
    common = ["train", DOOR, "--method", "policy_decorator", "--base", "mlp", "--base-ckpt", str(tiny_base(tmp_path)),
              "--steps", "1200", "--set", "method.H=1000", *[x for o in TINY for x in ("--set", o)], "--json",
              "--set", f"engine.env_workers={env_workers}"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    whole = tmp_path / "whole"
    subprocess.run(_bench(*common, "--out", str(whole)), check=True, env=env, capture_output=True)
    forked = [*common, "--set", "engine.eval_worker=True", "--out", str(tmp_path / "cut")]
    proc = subprocess.Popen(_bench(*forked), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    deadline = time.time() + 120
    while _logged_step(tmp_path / "cut") <= 600 and time.time() < deadline:  # past a checkpoint and the 600 evaluation
        time.sleep(0.02)
    # the run and its evaluation worker; with env workers, one per env pool and multiprocessing's resource tracker
    assert len(_living(proc.pid)) == (2 + 2 * env_workers + 1 if env_workers else 2), _living(proc.pid)
    os.kill(proc.pid, signal.SIGKILL)  # the run alone: its worker must follow
    proc.wait()
    while _living(proc.pid) and time.time() < deadline + 10:
        time.sleep(0.05)
    assert not _living(proc.pid)
    assert not (tmp_path / "cut" / "DONE").exists(), "killed before it finished"
    subprocess.run(_bench(*forked), check=True, env=env, capture_output=True)
    assert _comparable(tmp_path / "cut") == _comparable(whole)
