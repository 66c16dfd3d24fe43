"""Generated ManiSkill demos: success only, seeded, cached, resumable, and replayable open-loop."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tasks.dataset import DemoDataset
from tasks.demos import obtain
from tasks.envs import make_vec_env
from tasks.errors import BenchError


def test_generated_demos_are_successful_and_well_formed(stackcube_demos):
    data = stackcube_demos.dataset
    assert data.num_episodes == 3 and data.success_rate == 1.0
    assert (data.obs_dim, data.act_dim) == (48, 4)
    seeds = [e.seed for e in data.episodes]
    assert seeds == sorted(seeds) and len(set(seeds)) == 3
    for e in data.episodes:
        assert e.observations.shape == (len(e), 48) and e.final_observation.shape == (48,)
        assert np.abs(e.actions).max() <= 1.0
    assert stackcube_demos.report["attempts"] >= 3
    assert stackcube_demos.path.exists()


@pytest.mark.parametrize("terminate_on_success", [True, False])
def test_demos_replay_open_loop_to_success(stackcube_demos, terminate_on_success):
    """Control mode, seeding and data layout agree: replaying actions from the seed succeeds."""
    for episode in stackcube_demos.dataset.episodes:
        with make_vec_env("maniskill/StackCube", 1, seed=0, terminate_on_success=terminate_on_success) as env:
            obs = env.reset_envs([0], [episode.seed])
            np.testing.assert_allclose(obs[0].numpy(), episode.observations[0], atol=1e-5)
            results, success = [], []
            for action in episode.actions:
                step = env.step(action[None])
                results += step.episodes
                success.append(bool(step.success[0]))
                if step.done[0]:
                    break
            if terminate_on_success:
                (result,) = results
                assert result.success_once and result.success_at_end and not result.truncated
                assert result.length <= len(episode)
            else:
                assert not results, "without termination the episode runs on past success"
                assert success == episode.success.tolist(), "replay reproduces the recorded success"


def test_second_request_is_instant_and_subsets_reuse_the_cache(stackcube_demos):
    start = time.time()
    again = obtain("maniskill/StackCube", num=3, workers=2, progress=False)
    assert again.cached and time.time() - start < 2.0
    assert again.path == stackcube_demos.path
    smaller = obtain("maniskill/StackCube", num=2, progress=False)
    assert smaller.cached and smaller.dataset.num_episodes == 2
    assert [e.seed for e in smaller.dataset.episodes] == [e.seed for e in again.dataset.episodes[:2]]
    np.testing.assert_array_equal(smaller.dataset.episodes[1].actions, again.dataset.episodes[1].actions)


def test_tasks_without_a_generator_fail_cleanly():
    with pytest.raises(BenchError, match="positive"):
        obtain("maniskill/StackCube", num=0)


@pytest.mark.parametrize("file_hint", ["--from PATH", "--demos PATH", "--demos TASK=PATH"])
def test_no_generator_message_names_the_flag_of_the_command_in_use(file_hint):
    with pytest.raises(BenchError) as info:
        obtain("maniskill/TurnFaucet", num=1, file_hint=file_hint)
    message = str(info.value)
    assert message.endswith(f"pass a demonstration file with {file_hint}"), message
    assert "no motion-planning solution for TurnFaucet-v1" in message


def test_pushchair_says_it_is_not_in_maniskill3_and_offers_no_file_flag():
    with pytest.raises(BenchError) as info:
        obtain("maniskill/PushChair", num=1, file_hint="--demos PATH")
    message = str(info.value)
    assert "unavailable" in message and "ManiSkill3 does not include" in message, message
    assert "--demos" not in message and "--from" not in message, "a file cannot make the env exist"


def test_a_killed_generation_resumes_with_the_same_demos(stackcube_demos, tmp_path):
    cmd = [sys.executable, "-m", "bench.cli", "demos", "maniskill/StackCube", "--num", "5", "--workers", "1",
           "--out", str(tmp_path), "--json"]
    proc = subprocess.Popen(cmd, cwd=Path(__file__).parents[2], start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while not list(tmp_path.glob("partial_*.npz")) and proc.poll() is None and time.time() < deadline:
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)  # the workers too, mid-demo
    proc.wait()
    (partial,) = tmp_path.glob("partial_*.npz")
    saved = DemoDataset.load(partial).num_episodes
    assert 1 <= saved < 5
    resumed = obtain("maniskill/StackCube", num=5, out=tmp_path, workers=1, progress=False)
    assert not resumed.cached and resumed.report["resumed_from"] == saved
    assert not partial.exists() and resumed.dataset.num_episodes == 5
    seeds = [e.seed for e in resumed.dataset.episodes]
    assert seeds == sorted(seeds) and seeds[:3] == [e.seed for e in stackcube_demos.dataset.episodes]
    for mine, fresh in zip(resumed.dataset.episodes, stackcube_demos.dataset.episodes):
        np.testing.assert_array_equal(mine.actions, fresh.actions)  # as if never interrupted
