"""The Minari path, on a small Minari-format dataset of real Adroit Door steps written here."""

import gymnasium as gym
import numpy as np
import pytest

from tasks.demos import obtain
from tasks.errors import BenchError


@pytest.fixture
def minari_home(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    return tmp_path / "minari"


def _write_door_dataset(dataset_id, episodes=3, steps=15):
    import minari
    from minari.data_collector.episode_buffer import EpisodeBuffer

    from tasks.adroit import _register

    _register()
    env = gym.make("AdroitHandDoor-v1", max_episode_steps=steps)
    buffers, rng = [], np.random.default_rng(0)
    for k in range(episodes):
        obs, _ = env.reset(seed=k)
        observations, actions, rewards, success = [obs], [], [], [False]
        for _ in range(steps):
            action = rng.uniform(-1, 1, 28).astype(np.float32)
            obs, reward, _, _, info = env.step(action)
            observations.append(obs)
            actions.append(action)
            rewards.append(reward)
            success.append(info["success"])
        buffers.append(EpisodeBuffer(
            observations=np.array(observations), actions=np.array(actions), rewards=np.array(rewards),
            terminations=np.zeros(steps, bool), truncations=np.arange(steps) == steps - 1,
            infos={"success": np.array(success)}))
    minari.create_dataset_from_buffers(dataset_id, buffers, env=env, algorithm_name="random",
                                       author="bench tests", author_email="none",
                                       code_permalink="none")
    return buffers


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_minari_dataset_loads_into_the_common_type(minari_home):
    buffers = _write_door_dataset("bench/door/tiny-v0")
    result = obtain("adroit/Door", minari_id="bench/door/tiny-v0")
    data = result.dataset
    assert data.num_episodes == 3 and [len(e) for e in data.episodes] == [15] * 3
    np.testing.assert_allclose(data.episodes[0].observations, buffers[0].observations[:-1], rtol=1e-6)
    np.testing.assert_allclose(data.episodes[2].final_observation, buffers[2].observations[-1], rtol=1e-6)
    np.testing.assert_array_equal(data.episodes[1].actions, buffers[1].actions)
    assert data.success_rate == 0.0, "random actions do not open the door"
    assert str(result.path).startswith(str(minari_home))


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_minari_dims_are_checked_against_the_task(minari_home):
    _write_door_dataset("bench/door/tiny-v0", episodes=1, steps=3)
    with pytest.raises(BenchError, match="does not match adroit/Pen"):
        obtain("adroit/Pen", minari_id="bench/door/tiny-v0")


def test_missing_remote_dataset_fails_with_a_clear_message(minari_home):
    """D4RL door-human is not local; offline, the download must fail in one clear line."""
    try:
        result = obtain("adroit/Door")  # the task's default source: D4RL/door/human-v2
    except BenchError as error:
        message = str(error)
        assert "could not download Minari dataset 'D4RL/door/human-v2'" in message
        assert "--from PATH" in message and "\n" not in message
    else:  # a machine with network access really downloads it
        assert result.dataset.num_episodes == 25


def test_offline_download_fails_fast_in_one_line(tmp_path):
    """A host that cannot resolve (RFC 6761 ``.invalid``) is a real network failure, whatever
    the machine: the download client would retry it for ~25 s, printing a line each time."""
    import os
    import subprocess
    import sys
    import time
    from pathlib import Path

    env = {k: v for k, v in os.environ.items() if "proxy" not in k.lower()}
    env.update(HF_ENDPOINT="https://hub.invalid", MINARI_DATASETS_PATH=str(tmp_path / "minari"),
               BENCH_DATA=str(tmp_path / "data"))
    start = time.time()
    out = subprocess.run([str(Path(sys.executable).with_name("bench")), "demos", "adroit/Door"],
                         capture_output=True, text=True, timeout=120, env=env)
    seconds = time.time() - start
    lines = out.stderr.strip().splitlines()
    assert out.returncode == 1 and len(lines) == 1, out.stderr  # an environment problem
    assert "could not download Minari dataset 'D4RL/door/human-v2' (no network: cannot reach hub.invalid:443" \
        in lines[0]
    assert "--from PATH" in lines[0] and "minari download D4RL/door/human-v2" in lines[0]
    assert seconds < 15, f"{seconds:.1f} s"


def test_the_network_probe_goes_through_a_configured_proxy(monkeypatch):
    from tasks.minari_demos import _remote_host

    for name in ("https_proxy", "HTTPS_PROXY", "no_proxy", "NO_PROXY", "all_proxy", "ALL_PROXY"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("MINARI_REMOTE", "gcp://minari-datasets")
    assert _remote_host("D4RL/door/human-v2") == ("storage.googleapis.com", 443)
    monkeypatch.setenv("HTTPS_PROXY", "http://proxy.example:3128")
    assert _remote_host("D4RL/door/human-v2") == ("proxy.example", 3128)
    monkeypatch.setenv("NO_PROXY", "storage.googleapis.com")
    assert _remote_host("D4RL/door/human-v2") == ("storage.googleapis.com", 443)
    assert _remote_host("hf://farama-minari/D4RL/door/human-v2") == ("proxy.example", 3128)
