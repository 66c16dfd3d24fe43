"""FISH: the nearest-neighbour base with its anti-repeat rule, the offset composition, and a real
Door run (VINN at step 0, transport rewards, exact resume)."""

from __future__ import annotations

import numpy as np
import torch

from bench.rundir import RunFiles
from bench.training import build_engine, resolve
from methods.method import EXPLORE
from methods.plugins.fish import NearestNeighbourBase
from tests.conftest import extended_weights
from tests.methods.test_online import TINY
from tests.methods.test_rlpd import DOOR, record_door


def test_vinn_takes_the_nearest_frame_but_not_more_than_tolerance_times_in_its_memory():
    frames = np.array([[0.0], [1.0], [3.0], [10.0]], np.float32)
    actions = np.array([[0.1], [0.2], [0.3], [0.4]], np.float32)
    vinn = NearestNeighbourBase(frames, actions, num_envs=2, memory=3, tolerance=1)
    near_0 = torch.tensor([[0.2], [9.0]])
    picks = [vinn.act(near_0)[:, 0].tolist() for _ in range(5)]
    # env 0: frame 0 twice, then frame 1 while frame 0 fills 2 of the last 3, and so on
    assert [p[0] for p in picks] == np.float32([0.1, 0.1, 0.2, 0.2, 0.1]).tolist()
    assert [p[1] for p in picks] == np.float32([0.4, 0.4, 0.3, 0.3, 0.4]).tolist()
    before = [list(r) for r in vinn.recent]
    vinn.act(near_0[:1], envs=[1], update=False)  # a peek changes nothing
    assert vinn.recent == before
    vinn.reset(torch.tensor([True, False]))
    assert vinn.recent[0] == [] and vinn.recent[1] == before[1]


def fish_engine(path, dataset, steps=800):
    config = resolve(DOOR, "fish", None, seed=0, steps=steps, overrides=TINY)
    return build_engine(config, RunFiles(path / "run"), progress=False, demos=lambda num: dataset)


def test_fish_acts_as_vinn_plus_a_bounded_offset_and_resumes_exactly(tmp_path):
    dataset, _ = record_door()
    whole = fish_engine(tmp_path / "whole", dataset)
    method = whole.method
    method.agent = whole.agent
    obs = whole.env.reset()
    out = method.act(obs, EXPLORE, 0)
    base = out.extras["base"]
    expected_base = NearestNeighbourBase(*_demo_arrays(dataset), 2, 3, 1).act(obs)
    assert torch.equal(base, expected_base)
    assert torch.allclose(out.action[:, 0], (base + 0.2 * out.actor_out).clamp(-1, 1))
    assert method.critic_action(out.actor_out, {"base": base}, False).shape == (2, 56)
    whole.close()
    whole = fish_engine(tmp_path / "whole2", dataset)
    whole.run()
    first = whole.eval_rows[0]
    assert first["policy"] == "base" and first["updates"] == 0  # step 0: VINN alone
    rows = whole.buffer.data
    n = len(whole.buffer)
    assert torch.all(rows["reward"][:n] <= 0) and not torch.isin(rows["reward"][:n], torch.tensor([0.0, -1.0])).all()
    weights = torch.cat([p.flatten() for p in whole.agent.parameters()])
    whole.close()
    assert torch.equal(extended_weights(lambda steps: fish_engine(tmp_path / "part", dataset, steps), 400, 800), weights)


def _demo_arrays(dataset):
    return (np.concatenate([e.observations for e in dataset.episodes]).astype(np.float32),
            np.concatenate([e.actions for e in dataset.episodes]).astype(np.float32))
