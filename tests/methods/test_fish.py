"""FISH: the original anti-repeat buffer, VINN in the base representation with the offset
composition, and a real Door run (VINN at step 0, transport rewards, exact resume)."""

from __future__ import annotations

import numpy as np
import torch

from methods.finetune import demo_windows
from methods.method import EXPLORE
from methods.plugins.fish import NearestNeighbourBase
from tests.conftest import extended_weights
from tests.methods.test_finetune import BET
from tests.methods.test_online import engine_for
from tests.methods.test_rlpd import record_door


def test_the_anti_repeat_rule_follows_fishs_buffer_for_an_agent_stuck_at_one_observation():
    frames = torch.arange(10, dtype=torch.float32)[:, None]  # demo frames 0..9 on a line
    actions = np.arange(10, dtype=np.float32)[:, None] / 10
    vinn = NearestNeighbourBase(frames, actions, num_envs=2, size=3, tolerance=1)
    stuck = torch.tensor([[-0.5], [9.4]])  # env 0 nearest frame 0, then 1, 2, 3; env 1 from frame 9 down
    picks = [(vinn.act(stuck) * 10).round().long()[:, 0].tolist() for _ in range(8)]
    assert [p[0] for p in picks] == [0, 1, 2, 3, 3, 0, 1, 2]  # the original buffer's sequence (methods_spec 4)
    assert [p[1] for p in picks] == [9, 8, 7, 6, 6, 9, 8, 7]
    before = [r.state() for r in vinn.rules]
    vinn.act(stuck[:1], envs=[1], update=False)  # a peek changes nothing
    assert [r.state() for r in vinn.rules] == before
    vinn.reset(torch.tensor([True, False]))
    assert vinn.rules[0].state() == {"counts": {}, "exempted": []} and vinn.rules[1].state() == before[1]


def fish_engine(path, dataset, steps=800, overrides=()):
    return engine_for(path, "fish", overrides, steps=steps, arch="bet", demos=dataset, **BET)


def test_fish_acts_as_vinn_plus_a_bounded_offset_and_resumes_exactly(tmp_path):
    dataset, _ = record_door()
    whole = fish_engine(tmp_path / "whole", dataset)
    method = whole.method
    method.agent = whole.agent
    obs = whole.env.reset()
    out = method.act(obs, EXPLORE, 0)
    base = out.extras["base"]
    # VINN in the base's representation: the BeT's GPT features of each demo frame's window
    model, norm = method.base.model, method.base.norm
    demo_features = torch.cat([model.features(demo_windows(norm.obs(torch.from_numpy(e.observations)), 3))
                               for e in dataset.episodes]).detach()
    fresh_windows = norm.obs(obs)[:, None].expand(-1, 3, -1)  # an episode's first window repeats its first frame
    expected_base = NearestNeighbourBase(demo_features, _demo_arrays(dataset)[1], 2, 3, 1).act(
        model.features(fresh_windows).detach())
    assert torch.equal(base, expected_base)
    assert method.resolved()["features"] == 16 and method.resolved()["space"] == "base"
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


def test_fish_in_observation_space_runs_on_z_scored_observations(tmp_path):
    dataset, _ = record_door()
    engine = fish_engine(tmp_path, dataset, overrides=["method.space=obs"])
    obs = np.concatenate([e.observations for e in dataset.episodes])
    expected = (obs - obs.mean(0)) / np.maximum(obs.std(0), 1e-6)
    np.testing.assert_allclose(engine.method.vinn.frames.numpy(), expected, rtol=1e-4, atol=1e-4)
    engine.close()


def _demo_arrays(dataset):
    return (np.concatenate([e.observations for e in dataset.episodes]).astype(np.float32),
            np.concatenate([e.actions for e in dataset.episodes]).astype(np.float32))
