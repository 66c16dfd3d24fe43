"""Every task is a plain gymnasium env: gymnasium's own checker passes and ``bench/<Name>-v0``
ids make the same env bench steps (real simulators)."""

import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from tasks.envs import TaskEnv, make_env, make_vec_env
from tasks.errors import BenchError
from tasks.registry import TaskSpec, get_task, gym_id, list_tasks, register_task

# Warnings check_env gives that are true of these envs and harmless: state observations have no
# bounds, and we check the env as make_env/gym.make return it (wrapped) as well as unwrapped.
ACCEPTED_WARNINGS = ("observation space minimum value is -infinity",
                     "observation space maximum value is infinity",
                     "is different from the unwrapped version")
CHECKED = ["adroit/Door", "adroit/Pen", "adroit/Hammer", "adroit/Relocate", "maniskill/StackCube"]


@pytest.mark.parametrize("task_id", CHECKED)
def test_task_env_passes_gymnasium_check_env(task_id):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        env = make_env(task_id)
        check_env(env)  # recreates it from env.spec, resets and steps it with several seeds
        check_env(env.unwrapped)
        obs, _ = env.reset(seed=0)
        env.close()
    assert env.observation_space.dtype == np.float32 and obs.dtype == np.float32
    unexpected = [str(w.message) for w in caught if not any(a in str(w.message) for a in ACCEPTED_WARNINGS)]
    assert not unexpected, unexpected


@pytest.mark.parametrize("task_id", ["adroit/Door", "maniskill/StackCube"])
def test_gym_make_gives_the_env_bench_steps(task_id):
    spec = get_task(task_id)
    env = gym.make(gym_id(spec), terminate_on_success=False)
    assert isinstance(env.unwrapped, TaskEnv) and env.spec.id == gym_id(spec)
    assert env.unwrapped.terminate_on_success is False
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(5, spec.act_dim)).astype(np.float32)
    with make_vec_env(task_id, num_envs=1, seed=0, terminate_on_success=False) as vec:
        obs, _ = env.reset(seed=123)
        assert torch.equal(vec.reset_envs([0], [123])[0], torch.from_numpy(obs)), "same seed, same numbers"
        for action in actions:
            obs, reward, terminated, truncated, info = env.step(action)
            step = vec.step(action[None])
            assert torch.equal(step.obs[0], torch.from_numpy(obs))
            assert (reward, terminated, truncated) == (float(step.reward[0]), False, False)
            assert info["success"] == bool(step.success[0])
    env.close()


def test_every_task_is_registered_on_import_tasks():
    code = ("import gymnasium as gym\n"
            "env = gym.make('tasks:bench/Door-v0')\n"  # gymnasium imports `tasks` itself
            "print(type(env.unwrapped).__name__, len(env.reset(seed=0)[0]))\n"
            "print(' '.join(sorted(i for i in gym.registry if i.startswith('bench/'))))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    made, ids = out.stdout.splitlines()
    assert made == "TaskEnv 39"
    assert ids.split() == sorted(gym_id(t) for t in list_tasks())
    assert {"bench/Door-v0", "bench/StackCube-v0", "bench/PushChair-v0"} <= set(ids.split())


def test_unavailable_task_fails_in_one_line_through_gym_make():
    with pytest.raises(BenchError, match="unavailable: PushChair is a ManiSkill2") as info:
        gym.make("bench/PushChair-v0")
    assert "\n" not in str(info.value)


@pytest.fixture
def short_door():
    """A task registered here (and removed again): Door with a 7-step horizon."""
    from tasks import registry

    spec = register_task(TaskSpec(id="adroit/ShortDoor", suite="adroit", env_id="AdroitHandDoor-v1",
                                  obs_dim=39, act_dim=28, horizon=7))
    yield spec
    registry._TASKS.pop(spec.id)
    gym.registry.pop(gym_id(spec))


def test_a_new_task_gets_its_gymnasium_id(short_door):
    env = gym.make("bench/ShortDoor-v0")
    env.reset(seed=0)
    for t in range(1, 8):
        _, _, terminated, truncated, info = env.step(np.zeros(28, np.float32))
        assert truncated == (t == 7) and not terminated
    assert info["episode"]["length"] == 7
    env.close()
