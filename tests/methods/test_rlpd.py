"""RLPD and the offline transitions it learns from, on demos the tests record in the real Adroit envs."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from bench.training import resolve
from methods.offline import demo_transitions
from tasks.adroit import _register
from tasks.dataset import DemoDataset, Episode
from tasks.errors import BenchError
from tasks.registry import get_task
from tests.conftest import extended_weights
from tests.methods.test_online import TINY, engine_for

DOOR = "adroit/Door"


def record_door(episodes=3, steps=20, open_at=(None, 8, None), seed=100):
    """Random-action episodes of the real Door env, the door forced open before step ``open_at[i]``
    (set into the simulator, so the env's own test reports success; the forced observation is
    transition ``open_at[i] - 1``'s next one). No success is stored: the task's rule must find it.
    Returns the dataset and, per episode, (observations after each env step, the env's success there)."""
    _register()
    env = gym.make("AdroitHandDoor-v1")
    rng = np.random.default_rng(seed)
    data, flags = [], []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        observations, actions, success, after = [], [], [], []
        for t in range(steps):
            if t == open_at[i]:
                u = env.unwrapped
                qpos, qvel = u.data.qpos.copy(), u.data.qvel.copy()
                qpos[u.door_hinge_addrs] = 1.5
                u.set_state(qpos, qvel * 0)
                obs = u._get_obs()
            action = rng.uniform(-1, 1, 28).astype(np.float32) * 0.1
            observations.append(obs)
            actions.append(action)
            obs, _, _, _, info = env.step(action)
            success.append(info["success"])
            after.append(obs)
        data.append(Episode(np.array(observations, np.float32), np.array(actions), np.zeros(steps, np.float32),
                            final_observation=np.asarray(obs, np.float32)))
        flags.append((np.array(after), np.array(success)))
    env.close()
    return DemoDataset(data), flags


def test_the_adroit_success_rules_read_the_envs_own_test_off_the_observation():
    dataset, flags = record_door()
    spec = get_task(DOOR)
    for after, env_success in flags:
        np.testing.assert_array_equal(spec.success_from_obs(after), env_success)
    assert flags[1][1][8:].all() and not flags[0][1].any()
    # Pen: the pen at the goal and along its axis succeeds, tilted 60 degrees it does not
    pen = get_task("adroit/Pen").success_from_obs
    obs = np.zeros((2, 45))
    obs[:, 33:36] = [[0, 0, 1], [0, np.sin(np.pi / 3), np.cos(np.pi / 3)]]
    obs[:, 36:39] = [0, 0, 1]
    np.testing.assert_array_equal(pen(obs), [True, False])
    assert get_task("adroit/Hammer").success_from_obs is None  # its goal is not in the observation


def test_demo_transitions_end_at_the_first_success_and_need_a_next_observation():
    dataset, _ = record_door()
    spec = get_task(DOOR)
    rows = demo_transitions(dataset, spec)
    assert [len(r["reward"]) for r in rows] == [20, 8, 20]  # cut where the door is open
    assert rows[1]["terminated"].tolist() == [0.0] * 7 + [1.0] and rows[1]["reward"][-1] == 1.0
    assert rows[0]["terminated"].sum() == 0 and rows[0]["reward"].sum() == 0
    np.testing.assert_array_equal(rows[0]["next_obs"][-1], dataset.episodes[0].final_observation)
    np.testing.assert_array_equal(rows[0]["obs"][1:], rows[0]["next_obs"][:-1])
    no_final = DemoDataset([Episode(e.observations, e.actions, e.rewards) for e in dataset.episodes])
    assert [len(r["reward"]) for r in demo_transitions(no_final, spec)] == [19, 8, 19]
    recorded = DemoDataset([Episode(e.observations, e.actions, e.rewards, success=np.arange(20) == 3)
                            for e in dataset.episodes])  # a recorded success wins over the rule
    assert [len(r["reward"]) for r in demo_transitions(recorded, spec)] == [4, 4, 4]
    hammer = get_task("adroit/Hammer")
    unlabelled = DemoDataset([Episode(np.zeros((5, 46), np.float32), np.zeros((5, 26), np.float32), np.zeros(5))])
    with pytest.raises(BenchError, match="no success test"):
        demo_transitions(unlabelled, hammer)


TANH_BASE = {"tanh_head": True, "action_scale": 0.5}  # the paper's modified base (tab:bet_modified)


def rlpd_engine(path, dataset, overrides=(), steps=1200):
    return engine_for(path, "rlpd", overrides, steps=steps, demos=dataset, **TANH_BASE)


def test_rlpd_draws_half_of_every_batch_from_the_demos_and_resumes_exactly(tmp_path):
    dataset, _ = record_door()
    config = resolve(DOOR, "rlpd", "mlp", steps=1200, overrides=TINY)
    assert config.sac.critic_layer_norm and not config.sac.entropy_backup  # its run defaults
    assert resolve(DOOR, "rlpd", "mlp", overrides=["sac.critic_layer_norm=False"]).sac.critic_layer_norm is False
    whole = rlpd_engine(tmp_path / "whole", dataset)
    assert len(whole.offline) == 48 and whole.offline.data["terminated"].sum() == 1
    assert sorted(whole.offline.data["reward"].unique().tolist()) == [-1.0, 0.0]  # shifted like online rewards
    whole.run()
    assert whole.count.updates > 0 and whole.method.resolved()["demos"] == {
        "episodes": 3, "transitions": 48, "successful": 1}
    batch = whole._sample()
    half = whole.sac.batch_size // 2
    demo_obs = whole.offline.data["obs"]
    from_demos = [(row == demo_obs).all(1).any().item() for row in batch["obs"]]
    assert all(from_demos[half:]) and not any(from_demos[:half])
    weights = torch.cat([p.flatten() for p in whole.agent.parameters()])
    whole.close()
    assert torch.equal(extended_weights(lambda steps: rlpd_engine(tmp_path / "part", dataset, steps=steps), 800, 1200),
                       weights)


def test_offline_rows_get_the_same_n_step_returns_as_online_ones(tmp_path):
    dataset, _ = record_door()
    engine = rlpd_engine(tmp_path, dataset, ["sac.n_step=3"])
    gamma, rows = engine.sac.gamma, engine.offline.data
    assert len(engine.offline) == 48  # one row per demo step, the last two of each summed over fewer
    done = rows["terminated"] == 1
    # the rows reaching the success: the step itself (reward 0), one before (-1), two before (-1 - gamma)
    assert sorted(rows["reward"][done].tolist()) == pytest.approx(sorted([0.0, -1.0, -1.0 - gamma]))
    assert torch.isclose(rows["discount"][:, None], torch.tensor([gamma, gamma ** 2, gamma ** 3])).any(1).all()
    engine.close()
