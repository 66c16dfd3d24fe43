"""ManiSkill's batched simulation (``engine.sim_backend``): on the CPU backend (one env per scene,
ManiSkill's limit) the batched pool gives the per-env simulator's observations, rewards, final
observations and episodes to the bit, across auto-resets, a renewal and explicit seeds; an env
left out of a step is put back into its state; a run on it logs a per-env run's numbers. On a
machine with CUDA, the GPU scene's envs start their episodes where the CPU's do."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tasks.envs import make_vec_env
from tasks.errors import BenchError
from tasks.maniskill_batch import ManiSkillBatch
from tasks.registry import get_task
from tests.methods.test_online import engine_for
from tests.tasks.test_workers import _trace

STACKCUBE = "maniskill/StackCube"


def _single_env_trace(env, steps: int) -> list:
    rng = np.random.default_rng(1)
    out = [env.reset()]
    for t in range(steps):
        step = env.step(rng.uniform(-1, 1, (1, env.act_dim)))
        out += [step.obs, step.final_obs, step.reward, step.terminated, step.truncated, step.success,
                [e.as_dict() for e in step.episodes]]
        if t == 30:
            env.renew()
            out.append(env.restart([0]))
    out.append(env.reset_envs([0], [77]))
    return out


def test_the_batched_pool_steps_the_per_env_simulators_episodes():
    steps = get_task(STACKCUBE).horizon + 40  # across a truncation and its auto-reset
    with make_vec_env(STACKCUBE, 1, seed=5) as per_env, make_vec_env(STACKCUBE, 1, seed=5,
                                                                     sim_backend="cpu_batched") as batched:
        assert isinstance(batched._pool, ManiSkillBatch)
        ours, theirs = _single_env_trace(per_env, steps), _single_env_trace(batched, steps)
        assert per_env.state_dict() == batched.state_dict()
    ended = 0
    for a, b in zip(ours, theirs, strict=True):
        if isinstance(a, list):
            assert a == b
            ended += len(a)
        else:
            assert torch.equal(a, b)
    assert ended == 1


def test_an_env_left_out_of_a_step_keeps_its_state():
    spec = get_task(STACKCUBE)
    rng = np.random.default_rng(0)
    actions = [rng.uniform(-1, 1, (1, spec.act_dim)).astype(np.float32) for _ in range(4)]
    pools = [ManiSkillBatch(spec, 1, "physx_cpu") for _ in range(2)]
    try:
        for pool in pools:
            pool.reset([0], [11])
            pool.step([0], actions[0])
        resting = pools[1]
        state = resting.env.unwrapped.get_state()
        assert resting.step([], actions[1]) == []  # the scene stepped, env 0 sat it out
        # put back to float rounding (the robot's root pose goes through a sapien.Pose: ~1e-8)
        torch.testing.assert_close(resting.env.unwrapped.get_state(), state, atol=1e-6, rtol=0)
        for a in actions[2:]:
            (moved, _, _, _, info), (kept, _, _, _, kept_info) = (pool.step([0], a)[0] for pool in pools)
            np.testing.assert_allclose(kept, moved, atol=1e-5)
            assert info == kept_info  # the same step count, success and return
        assert not np.allclose(moved, pools[0].reset([0], [11])[0])
    finally:
        for pool in pools:
            pool.close()


@pytest.mark.slow
def test_a_run_on_the_batched_backend_logs_the_numbers_of_a_per_env_run(tmp_path):
    rows = {}
    for backend in ("cpu", "cpu_batched"):
        engine = engine_for(tmp_path / backend, "policy_decorator",
                            [f"engine.sim_backend={backend}", "engine.num_envs=1", "engine.eval_envs=1",
                             "engine.eval_episodes=2", "sac.learning_starts=100"],
                            steps=300, task=STACKCUBE)
        engine.run()
        rows[backend] = ([{k: v for k, v in r.items() if k != "wall_time"} for r in engine.eval_rows],
                         torch.cat([p.flatten() for p in engine.agent.parameters()]))
        engine.close()
    assert rows["cpu"][0] == rows["cpu_batched"][0] and len(rows["cpu"][0]) >= 2
    assert torch.equal(rows["cpu"][1], rows["cpu_batched"][1])


def test_batched_backends_refuse_what_they_cannot_do():
    with pytest.raises(BenchError, match="one env per scene, not 2"):
        make_vec_env(STACKCUBE, 2, seed=0, sim_backend="cpu_batched")
    with pytest.raises(BenchError, match="ManiSkill's; this task is adroit's"):
        make_vec_env("adroit/Door", 1, seed=0, sim_backend="cpu_batched")
    with pytest.raises(BenchError, match="no env workers"):
        make_vec_env(STACKCUBE, 1, seed=0, sim_backend="cpu_batched", workers=1)
    with pytest.raises(BenchError, match="choose|one of cpu, gpu, cpu_batched"):
        make_vec_env(STACKCUBE, 1, seed=0, sim_backend="vulkan")
    if not torch.cuda.is_available():
        with pytest.raises(BenchError, match="needs CUDA"):
            make_vec_env(STACKCUBE, 4, seed=0, sim_backend="gpu")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA (ManiSkill's GPU simulation)")
def test_gpu_scene_envs_start_where_the_per_env_simulators_do():
    with make_vec_env(STACKCUBE, 3, seed=3) as per_env, make_vec_env(STACKCUBE, 3, seed=3, sim_backend="gpu") as gpu:
        torch.testing.assert_close(gpu.reset(), per_env.reset(), atol=1e-4, rtol=0)
        trace = _trace(gpu, 12)  # steps with envs left out, a renewal, explicit seeds: it runs
        assert all(torch.isfinite(t).all() for t in trace if torch.is_tensor(t))


def test_the_engine_refuses_a_sim_backend_it_cannot_run_before_any_work():
    from methods.engine import EngineConfig

    with pytest.raises(ValueError, match="sim_backend must be one of cpu, gpu, cpu_batched"):
        EngineConfig(sim_backend="isaac")
    with pytest.raises(ValueError, match="env_workers must be 0"):
        EngineConfig(sim_backend="cpu_batched", env_workers=2)
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="sees no CUDA device"):
            EngineConfig(sim_backend="gpu")
