"""Rollout modes of the frozen base: eval (deterministic) and dropout (seeded, stochastic)."""

import copy

import numpy as np
import pytest
import torch

from methods.base.frozen import FrozenPolicy, load_frozen_policy, load_model, save_checkpoint
from methods.base.models import ARCHITECTURES, dropout_archs, get_arch
from tasks.dataset import DemoDataset, Episode
from tasks.errors import BenchError

OBS, ACT = 6, 3
BET = {"context": 4, "layers": 1, "embed": 32, "heads": 2, "clusters": 3, "dropout": 0.1}


def tiny_data() -> DemoDataset:
    rng = np.random.default_rng(0)
    eps = [Episode(rng.normal(size=(30, OBS)).astype(np.float32), rng.uniform(-1, 1, (30, ACT)).astype(np.float32),
                   np.zeros(30, np.float32)) for _ in range(3)]
    return DemoDataset(eps, {"task": "test"})


def make_model(arch="bet", **config):
    cls, config_cls = get_arch(arch)
    torch.manual_seed(0)
    model = cls(OBS, ACT, config_cls(**config))
    data = tiny_data()
    model.prepare(torch.from_numpy(np.concatenate([e.actions for e in data.episodes])),
                  torch.Generator().manual_seed(0))
    return model, data


def rollout(policy, obs, steps):
    return torch.stack([policy.act(obs) for _ in range(steps)])


def test_only_archs_with_dropout_layers_declare_it():
    for name, (cls, config_cls) in ARCHITECTURES.items():
        model = cls(OBS, ACT, config_cls())
        assert (model.dropout_rate() > 0) == cls.has_dropout, name
    assert dropout_archs() == ["bet"]


def test_dropout_mode_is_seeded_stochastic_and_leaves_the_global_rng_alone():
    model, data = make_model(**BET)
    obs = torch.randn(2, OBS)  # the same obs every step: the history stays the same
    evaluating = FrozenPolicy(model, data.stats, 2, seed=0)
    assert not evaluating.stochastic and evaluating.rollout_mode == "eval"
    runs = []
    for global_seed in (1, 2):  # the global RNG's state must not matter
        torch.manual_seed(global_seed)
        before = torch.get_rng_state()
        # shares the model with the eval-mode policy, as online methods' train/eval bases do
        policy = FrozenPolicy(model, data.stats, 2, seed=5, rollout_mode="dropout")
        runs.append(rollout(policy, obs, 6))
        assert torch.equal(torch.get_rng_state(), before), "dropout mode consumed the global RNG"
        eval_actions = rollout(evaluating, obs, 3)
        assert torch.equal(eval_actions, eval_actions[:1].expand(3, -1, -1)), "eval mode must be deterministic"
    assert policy.stochastic
    assert torch.equal(runs[0], runs[1]), "the same seed gives the same actions"
    steps_differ = [not torch.equal(runs[0][t], runs[0][0]) for t in range(1, 6)]
    assert all(steps_differ), "dropout masks change step to step"
    assert not torch.equal(runs[0][0, 0], runs[0][0, 1]), "and env to env"
    other = rollout(FrozenPolicy(model, data.stats, 2, seed=6, rollout_mode="dropout"), obs, 6)
    assert not torch.equal(other, runs[0])
    assert not torch.allclose(runs[0][0], eval_actions[0])


def test_peek_does_not_change_the_dropout_rollout():
    model, data = make_model(**BET)
    seq = torch.randn(6, 2, OBS)
    plain = FrozenPolicy(model, data.stats, 2, seed=3, rollout_mode="dropout")
    expected = torch.stack([plain.act(o) for o in seq])
    peeking = FrozenPolicy(model, data.stats, 2, seed=3, rollout_mode="dropout")
    got = []
    for t in range(6):
        got.append(peeking.act(seq[t]))
        peeking.peek(seq[min(t + 1, 5)], continuing=torch.tensor([True, t % 2 == 0]))
        peeking.peek_chunk(seq[t], torch.tensor([True, False]))
    assert torch.equal(torch.stack(got), expected)


def test_state_dict_round_trip_reproduces_dropout_actions_exactly():
    model, data = make_model(**BET)
    seq = torch.randn(8, 2, OBS)
    policy = FrozenPolicy(model, data.stats, 2, seed=4, rollout_mode="dropout")
    for o in seq[:4]:
        policy.act(o)
    state = copy.deepcopy(policy.state_dict())
    expected = torch.stack([policy.act(o) for o in seq[4:]])
    resumed = FrozenPolicy(copy.deepcopy(model), data.stats, 2, seed=99, rollout_mode="dropout")
    torch.manual_seed(123)  # a resumed process has another global RNG state
    resumed.load_state_dict(state)
    assert torch.equal(torch.stack([resumed.act(o) for o in seq[4:]]), expected)
    with pytest.raises(BenchError, match="rollout mode 'dropout'"):
        FrozenPolicy(model, data.stats, 2).load_state_dict(state)


def test_checkpoints_record_the_preferred_mode(tmp_path):
    model, data = make_model(**BET)
    path = save_checkpoint(tmp_path / "bet.pt", model, data.stats, "adroit/Door", rollout_mode="dropout")
    assert load_model(path)[2]["rollout_mode"] == "dropout"
    policy = load_frozen_policy(path, 2, seed=1)
    assert policy.rollout_mode == "dropout" and policy.stochastic
    assert load_frozen_policy(path, 2, rollout_mode="eval").rollout_mode == "eval"
    payload = torch.load(path, weights_only=True)
    del payload["rollout_mode"]  # a checkpoint from before rollout modes
    torch.save(payload, tmp_path / "old.pt")
    assert load_model(tmp_path / "old.pt")[2]["rollout_mode"] == "eval"
    assert load_frozen_policy(tmp_path / "old.pt", 2).rollout_mode == "eval"
    obs = torch.randn(2, OBS)
    direct = FrozenPolicy(model, data.stats, 2, seed=1, rollout_mode="dropout")
    assert torch.equal(rollout(load_frozen_policy(path, 2, seed=1), obs, 3), rollout(direct, obs, 3))


def test_dropout_mode_without_dropout_fails_in_one_line(tmp_path):
    for arch, config in (("mlp", {"hidden": 16, "layers": 1}), ("bet", {**BET, "dropout": 0.0})):
        model, data = make_model(arch, **config)
        with pytest.raises(BenchError, match=r"needs a base with dropout \(bet with dropout > 0\)") as info:
            FrozenPolicy(model, data.stats, 1, rollout_mode="dropout")
        assert "\n" not in str(info.value) and arch in str(info.value)
        path = save_checkpoint(tmp_path / f"{arch}.pt", model, data.stats, "adroit/Door")
        with pytest.raises(BenchError, match="needs a base with dropout"):
            load_frozen_policy(path, 1, rollout_mode="dropout")
    with pytest.raises(BenchError, match="did you mean 'dropout'"):
        FrozenPolicy(model, data.stats, 1, rollout_mode="dropuot")
