"""Envs in worker processes (``engine.env_workers``): the same observations, rewards, final
observations and episodes as the same envs stepped in the training process, in env order
(3 envs on 2 workers: worker 0 holds envs 0 and 2, so answers gathered in worker order would
put env 2 before env 1); a worker's failure is an error naming it; a run on workers logs the
numbers of a run without."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tasks.envs import make_vec_env
from tasks.errors import BenchError
from tasks.workers import WorkerEnvs
from tests.methods.test_online import engine_for


def _trace(env, steps: int, seed: int = 0) -> list:
    rng = np.random.default_rng(seed)
    out = [env.reset()]
    for t in range(steps):
        active = None if t % 3 else np.array([True, t % 2 == 0, True])
        step = env.step(rng.uniform(-1, 1, (env.num_envs, env.act_dim)), active)
        out += [step.obs, step.final_obs, step.reward, step.terminated, step.truncated, step.success,
                [e.as_dict() for e in step.episodes]]
        if t == min(20, steps // 2):  # a cut, as the engine's: fresh simulators, the next seeds of the sequence
            env.renew()
            out.append(env.restart([2, 0, 1]))
    out.append(env.reset_envs([1, 2], [77, 78]))
    return out


@pytest.mark.parametrize("task_id,steps", [("adroit/Door", 330), ("maniskill/StackCube", 12)])
def test_workers_step_the_same_episodes_in_env_order(task_id, steps):
    with make_vec_env(task_id, 3, seed=5) as local, make_vec_env(task_id, 3, seed=5, workers=2) as remote:
        ours, theirs = _trace(local, steps), _trace(remote, steps)
        assert local.state_dict() == remote.state_dict()
    assert len(ours) == len(theirs)
    ended = 0
    for a, b in zip(ours, theirs):
        if isinstance(a, list):
            assert a == b
            ended += len(a)
        else:
            assert torch.equal(a, b)
    if task_id == "adroit/Door":
        assert ended >= 2, "the trace should cross auto-resets (Door's horizon is 300)"


def _broken_env():
    raise RuntimeError("no simulator here")


def test_a_workers_failure_is_an_error_that_names_it():
    with pytest.raises(BenchError, match=r"env worker 0 failed:(.|\n)*no simulator here"):
        WorkerEnvs(_broken_env, 2, 1)


def test_closing_leaves_no_worker_behind():
    env = make_vec_env("adroit/Door", 2, seed=0, workers=2)
    procs = list(env._pool._procs)
    assert all(p.is_alive() for p in procs) and len(procs) == 2
    env.close()
    assert not any(p.is_alive() for p in procs)
    with pytest.raises(BenchError, match="env workers must be >= 0"):
        make_vec_env("adroit/Door", 2, seed=0, workers=-1)


@pytest.mark.slow
def test_a_run_on_workers_logs_the_numbers_of_a_run_without(tmp_path):
    rows = {}
    for workers in (0, 2):
        engine = engine_for(tmp_path / str(workers), "policy_decorator", [f"engine.env_workers={workers}",
                                                                          "engine.num_envs=3"], steps=900)
        engine.run()
        rows[workers] = ([{k: v for k, v in r.items() if k != "wall_time"} for r in engine.eval_rows],
                         torch.cat([p.flatten() for p in engine.agent.parameters()]))
        engine.close()
    assert rows[0][0] == rows[2][0] and len(rows[0][0]) >= 2
    assert torch.equal(rows[0][1], rows[2][1])
