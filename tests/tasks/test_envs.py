"""Every available task builds, resets deterministically, steps and reports success (real sims)."""

import numpy as np
import pytest
import torch

from tasks.envs import EpisodeResult, episode_seed, make_vec_env
from tasks.errors import BenchError
from tasks.registry import list_tasks

AVAILABLE = [t.id for t in list_tasks() if t.availability()[0]]


@pytest.mark.parametrize("task_id", AVAILABLE)
def test_task_resets_deterministically_and_steps(task_id):
    with make_vec_env(task_id, num_envs=2, seed=7) as env, make_vec_env(task_id, num_envs=1, seed=7) as twin:
        obs = env.reset()
        assert obs.shape == (2, env.obs_dim) and obs.dtype == torch.float32
        assert torch.equal(twin.reset()[0], obs[0]), "same seed must give the same first obs"
        assert not torch.equal(obs[0], obs[1]), "envs must get different seeds"
        again = env.reset_envs([0, 1], env.current_seeds)
        assert torch.equal(again, obs)
        step = env.step(torch.zeros(2, env.act_dim))
        assert step.obs.shape == (2, env.obs_dim)
        for name in ("reward", "terminated", "truncated", "success"):
            assert getattr(step, name).shape == (2,)
        assert step.success.dtype == torch.bool
        assert torch.equal(step.reward, step.success.float()), "reward is sparse success"


@pytest.mark.parametrize("task_id", ["adroit/Door", "maniskill/StackCube"])
def test_renew_gives_fresh_envs_that_continue_the_seed_sequence(task_id):
    with make_vec_env(task_id, num_envs=2, seed=3) as env, make_vec_env(task_id, num_envs=2, seed=3) as twin:
        env.reset()
        env.step(torch.zeros(2, env.act_dim))
        before = [id(e) for e in env.envs]
        counts = list(env.episode_counts)
        env.renew()
        assert all(id(e) != b for e, b in zip(env.envs, before)) and env.episode_counts == counts
        obs = env.restart([0, 1])  # the next seeds of the sequence, in the new simulators
        twin.load_state_dict({**env.state_dict()})
        assert torch.equal(obs, twin.reset_envs([0, 1], env.current_seeds))


@pytest.mark.parametrize("task_id", ["adroit/Door", "maniskill/StackCube"])
def test_episode_truncates_at_horizon_and_reports_both_successes(task_id):
    with make_vec_env(task_id, num_envs=1, seed=0) as env:
        env.reset()
        first_seed = env.current_seeds[0]
        rng = np.random.default_rng(0)
        for t in range(env.horizon):
            step = env.step(rng.uniform(-1, 1, size=(1, env.act_dim)))
            if step.done[0]:
                break
        assert t == env.horizon - 1 and bool(step.truncated[0]) and not bool(step.terminated[0])
        (episode,) = step.episodes
        assert isinstance(episode, EpisodeResult)
        assert (episode.length, episode.seed, episode.truncated) == (env.horizon, first_seed, True)
        assert episode.success_once in (False, True) and episode.success_at_end in (False, True)
        assert env.current_seeds[0] == episode_seed(0, 0, 1), "auto-reset continues the seed sequence"
        assert not torch.equal(step.final_obs, step.obs), "final_obs is the last obs, obs the new one"


def test_episode_seeds_are_deterministic_and_distinct():
    seeds = {episode_seed(3, i, k) for i in range(4) for k in range(50)}
    assert len(seeds) == 200 and episode_seed(3, 1, 2) == episode_seed(3, 1, 2)
    assert all(0 <= s < 2**31 for s in seeds)


def test_bad_action_shape_is_rejected():
    with make_vec_env("adroit/Door", num_envs=2, seed=0) as env:
        env.reset()
        with pytest.raises(ValueError, match="shape"):
            env.step(torch.zeros(2, 3))


@pytest.mark.parametrize("task_id", ["maniskill/PushChair", "maniskill/TurnFaucet"])
def test_unavailable_tasks_fail_cleanly(task_id):
    from tasks.registry import get_task

    if get_task(task_id).availability()[0]:
        pytest.skip("available on this machine")
    with pytest.raises(BenchError, match="unavailable"):
        make_vec_env(task_id, num_envs=1, seed=0)
