"""Base policies: every architecture learns, round-trips, and keeps per-env state correctly."""

import copy

import numpy as np
import pytest
import torch

from methods.base.frozen import FrozenPolicy, Normalizer, load_frozen_policy, save_checkpoint
from methods.base.models import ARCHITECTURES, get_arch
from methods.base.train import WindowSampler
from tasks.dataset import DemoDataset, Episode
from tasks.errors import BenchError

ARCHS = sorted(ARCHITECTURES)
OBS, ACT = 6, 3
SMALL = {"bet": {"context": 4, "layers": 1, "embed": 32, "heads": 2, "clusters": 3, "dropout": 0.0},
         "diffusion": {"down_dims": (16, 32), "step_embed": 16, "groups": 4, "pred_horizon": 8},
         "rnn": {"hidden": 32, "layers": 1, "history": 4},
         "cnn": {"channels": 16, "history": 4},
         "mlp": {"hidden": 32, "layers": 2}}


def tiny_dataset(episodes=6, length=30, seed=0) -> DemoDataset:
    """Actions are a smooth function of the observation, so a policy can learn them."""
    rng = np.random.default_rng(seed)
    w = rng.normal(size=(OBS, ACT))
    eps = []
    for _ in range(episodes):
        obs = np.cumsum(rng.normal(scale=0.3, size=(length, OBS)), axis=0).astype(np.float32)
        act = np.tanh(obs @ w / 3).astype(np.float32)
        eps.append(Episode(obs, act, np.zeros(length, np.float32)))
    return DemoDataset(eps, {"task": "test"})


def make_model(arch):
    cls, config_cls = get_arch(arch)
    torch.manual_seed(0)
    return cls(OBS, ACT, config_cls(**SMALL[arch]))


@pytest.mark.parametrize("arch", ARCHS)
def test_loss_decreases(arch):
    data = tiny_dataset()
    model = make_model(arch)
    sampler = WindowSampler(data, model.window, Normalizer(data.stats))
    gen = torch.Generator().manual_seed(0)
    model.prepare(sampler.actions, gen)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(60):
        obs, act = sampler.batch(torch.randint(len(sampler), (64,), generator=gen))
        loss = model.loss(obs, act)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert np.mean(losses[-10:]) < 0.7 * np.mean(losses[:10]), losses[::10]


def test_windows_pad_by_repeating_episode_edges():
    data = tiny_dataset(episodes=2, length=5)
    model = make_model("diffusion")  # obs horizon 2, actions from t-1 for 8 steps
    sampler = WindowSampler(data, model.window, Normalizer(data.stats))
    assert len(sampler) == 10
    assert sampler.obs_index[0].tolist() == [0, 0] and sampler.obs_index[5].tolist() == [5, 5]
    assert sampler.act_index[4].tolist() == [3, 4, 4, 4, 4, 4, 4, 4]


def _policy(arch, num_envs, seed=0):
    data = tiny_dataset()
    model = make_model(arch)
    model.prepare(torch.from_numpy(np.concatenate([e.actions for e in data.episodes])),
                  torch.Generator().manual_seed(0))
    return FrozenPolicy(model, data.stats, num_envs, seed=seed, task_id="adroit/Door"), data


@pytest.mark.parametrize("arch", ARCHS)
def test_checkpoint_round_trip_gives_identical_actions(arch, tmp_path):
    policy, data = _policy(arch, 2, seed=3)
    path = save_checkpoint(tmp_path / "p.pt", policy.model, data.stats, "adroit/Door")
    obs = torch.randn(5, 2, OBS)
    runs = []
    for _ in range(2):
        loaded = load_frozen_policy(path, num_envs=2, task_id="adroit/Door", seed=3)
        runs.append(torch.stack([loaded.act(o) for o in obs]))
    original = FrozenPolicy(copy.deepcopy(policy.model), data.stats, 2, seed=3)
    expected = torch.stack([original.act(o) for o in obs])
    assert torch.equal(runs[0], runs[1]) and torch.equal(runs[0], expected)
    assert loaded.chunk_len == (4 if arch == "diffusion" else 1)
    assert loaded.stochastic == (arch == "diffusion")


def test_checkpoint_mismatches_fail_in_one_line(tmp_path):
    policy, data = _policy("mlp", 1)
    path = save_checkpoint(tmp_path / "p.pt", policy.model, data.stats, "adroit/Door")
    with pytest.raises(BenchError, match="trained on adroit/Door, not adroit/Pen"):
        load_frozen_policy(path, 1, task_id="adroit/Pen")
    with pytest.raises(BenchError, match="obs/action dims"):
        load_frozen_policy(path, 1, expect_dims=(39, 28))
    payload = torch.load(path, weights_only=True)
    payload["state_dict"]["net.0.weight"] = torch.zeros(32, OBS + 1)
    torch.save(payload, tmp_path / "bad.pt")
    with pytest.raises(BenchError, match="does not fit") as info:
        load_frozen_policy(tmp_path / "bad.pt", 1)
    assert "\n" not in str(info.value)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(BenchError, match="cannot read"):
        load_frozen_policy(tmp_path / "junk.pt", 1)


@pytest.mark.parametrize("arch", ["bet", "rnn", "cnn", "mlp"])
def test_history_resets_per_env(arch):
    """Two envs that reset at different times act exactly like two single-env policies created
    fresh at each env's last reset (so a reset that forgot nothing would be caught), and a reset
    changes the actions exactly while the history window reaches back past it."""
    both, _ = _policy(arch, 2)
    never_reset, _ = _policy(arch, 2)
    singles = [_policy(arch, 1)[0] for _ in range(2)]
    torch.manual_seed(1)
    seq = torch.randn(12, 2, OBS)
    resets = {4: [False, True], 7: [True, False], 9: [False, True]}
    changed = torch.zeros(12, 2, dtype=torch.bool)
    for t in range(12):
        if t in resets:
            mask = torch.tensor(resets[t])
            both.reset(mask)
            for i in range(2):
                if mask[i]:
                    singles[i] = _policy(arch, 1)[0]
        joint = both.act(seq[t])
        for i in range(2):
            assert torch.allclose(joint[i], singles[i].act(seq[t, i:i + 1])[0], atol=1e-5), (t, i)
        changed[t] = ~torch.isclose(joint, never_reset.act(seq[t]), atol=1e-4).all(-1)
    expected = torch.zeros(12, 2, dtype=torch.bool)
    if arch != "mlp":  # no history, no effect; else for the 3 steps the 4-frame window spans the reset
        expected[7:10, 0] = expected[4:7, 1] = expected[9:12, 1] = True
    assert torch.equal(changed, expected), changed.int().T


def test_diffusion_chunks_are_queued_and_reset_per_env():
    policy, _ = _policy("diffusion", 2)
    calls = []
    predict = policy.model.predict
    policy.model.predict = lambda obs, gen=None: calls.append(len(obs)) or predict(obs, gen)
    obs = torch.randn(2, OBS)
    first = [policy.act(obs) for _ in range(3)]
    assert calls == [2], "one chunk for both envs, then actions come from the queue"
    assert not torch.equal(first[0], first[1]), "the chunk's actions differ step to step"
    policy.reset(torch.tensor([False, True]))
    policy.act(obs)
    assert calls == [2, 1], "only the reset env predicts a new chunk"
    policy.act(obs)
    assert calls == [2, 1, 1], "env 0 finished its chunk of 4"


@pytest.mark.parametrize("arch", ["bet", "diffusion"])
def test_peek_leaves_the_rollout_untouched(arch):
    seq = torch.randn(8, 2, OBS)
    plain, _ = _policy(arch, 2)
    expected = torch.stack([plain.act(o) for o in seq])
    peeking, _ = _policy(arch, 2)
    got = []
    for t in range(8):
        got.append(peeking.act(seq[t]))
        nxt = seq[min(t + 1, 7)]
        peeked = peeking.peek(nxt, continuing=torch.tensor([True, t % 3 != 0]))
        if t == 7:
            continue
        if arch == "bet" or t % 4 != 3:  # a diffusion chunk's queued actions are known in advance
            assert torch.allclose(peeked[0], expected[t + 1, 0], atol=1e-5), ("peek = the next act", t)
        if arch == "bet" and t % 3 == 0:  # env 1's episode ends: as a fresh policy's first action
            fresh, _ = _policy(arch, 1)
            assert torch.allclose(peeked[1], fresh.act(nxt[1:2])[0], atol=1e-5), t
    assert torch.equal(torch.stack(got), expected)


def test_wrong_shape_observations_are_rejected():
    policy, _ = _policy("mlp", 2)
    with pytest.raises(BenchError, match=r"shape \(2, 6\)"):
        policy.act(torch.zeros(3, OBS))
    with pytest.raises(BenchError, match="shape"):
        policy.peek(torch.zeros(2, OBS + 1))
