"""The replay buffer: ring overwrite order, sampling only stored rows, checkpoint round trip."""

import pytest
import torch

from methods.replay import NStepReturns, ReplayBuffer

FIELDS = {"obs": 2, "next_obs": 2, "actor_out": 1, "reward": 0, "terminated": 0}


def rows(ids):
    """One row per id, every field derived from it, so a row can be recognised in any field."""
    i = torch.tensor(ids, dtype=torch.float32)
    return {"obs": torch.stack([i, -i], 1), "next_obs": torch.stack([i + 0.5, i * 2], 1),
            "actor_out": (i / 10)[:, None], "reward": i, "terminated": (i % 2 == 1).float()}


def assert_rows_consistent(data):
    r = data["reward"]
    assert torch.equal(data["obs"], torch.stack([r, -r], 1))
    assert torch.equal(data["next_obs"], torch.stack([r + 0.5, r * 2], 1))
    assert torch.equal(data["actor_out"][:, 0], r / 10)
    assert torch.equal(data["terminated"], (r % 2 == 1).float())


def test_add_wraps_around_overwriting_the_oldest_in_order():
    buf = ReplayBuffer(5, FIELDS)
    buf.add(rows([10, 11, 12]))
    assert (len(buf), buf.pos) == (3, 3)
    assert buf.data["reward"].tolist() == [10, 11, 12, 0, 0]
    buf.add(rows([13, 14, 15]))
    assert (len(buf), buf.pos) == (5, 1)
    assert buf.data["reward"].tolist() == [15, 11, 12, 13, 14], "15 overwrote the oldest, 10"
    buf.add(rows([16, 17, 18]))
    assert (len(buf), buf.pos) == (5, 4)
    assert buf.data["reward"].tolist() == [15, 16, 17, 18, 14]
    assert_rows_consistent(buf.data)


def test_add_accepts_a_column_for_scalar_fields_and_stores_float32():
    buf = ReplayBuffer(4, FIELDS)
    r = rows([1, 2])
    r["reward"], r["terminated"] = r["reward"][:, None].double(), torch.tensor([[False], [True]])
    buf.add(r)
    assert buf.data["reward"].dtype == torch.float32 and buf.data["reward"].shape == (4,)
    assert buf.data["reward"][:2].tolist() == [1.0, 2.0]
    assert buf.data["terminated"][:2].tolist() == [0.0, 1.0]


def test_sample_returns_only_stored_rows_before_the_buffer_is_full():
    buf = ReplayBuffer(100, FIELDS)
    buf.add(rows([1, 2, 3, 4]))
    batch = buf.sample(2000, torch.Generator().manual_seed(0))
    assert set(batch["reward"].tolist()) == {1.0, 2.0, 3.0, 4.0}, "all stored rows, no empty slots"
    assert batch["obs"].shape == (2000, 2) and batch["reward"].shape == (2000,)
    assert_rows_consistent(batch)
    counts = torch.bincount(batch["reward"].long(), minlength=5)[1:]
    assert counts.min() > 400, counts  # uniform: 500 each expected


def test_state_dict_round_trip_after_a_wrap_gives_the_same_samples(tmp_path):
    buf = ReplayBuffer(5, FIELDS)
    buf.add(rows([0, 1, 2]))
    buf.add(rows([3, 4, 5, 6]))
    torch.save(buf.state_dict(), tmp_path / "buffer.pt")  # as the engine's checkpoint does
    restored = ReplayBuffer(5, FIELDS)
    restored.load_state_dict(torch.load(tmp_path / "buffer.pt", weights_only=True))
    assert (restored.pos, len(restored)) == (buf.pos, len(buf)) == (2, 5)
    for seed in (0, 1):
        a, b = buf.sample(64, torch.Generator().manual_seed(seed)), restored.sample(64, torch.Generator().manual_seed(seed))
        assert all(torch.equal(a[k], b[k]) for k in FIELDS)
    for target in (buf, restored):  # the next write goes to the same slot in both
        target.add(rows([7]))
    assert restored.data["reward"].tolist() == buf.data["reward"].tolist() == [5, 6, 7, 3, 4]


def test_state_dict_round_trip_before_a_wrap_keeps_the_empty_tail():
    buf = ReplayBuffer(6, FIELDS)
    buf.add(rows([1, 2]))
    restored = ReplayBuffer(6, FIELDS)
    restored.load_state_dict(buf.state_dict())
    assert (restored.pos, len(restored)) == (2, 2)
    restored.add(rows([3]))
    assert restored.data["reward"].tolist() == [1, 2, 3, 0, 0, 0]


def test_rows_missing_a_field_are_rejected_by_name():
    buf = ReplayBuffer(5, FIELDS)
    r = rows([1])
    del r["next_obs"]
    with pytest.raises(KeyError, match=r"lack fields \['next_obs'\]"):
        buf.add(r)
    assert len(buf) == 0 and buf.pos == 0
    assert buf.data["obs"].abs().sum() == 0, "nothing half-written before the error"


def test_loading_a_buffer_with_other_field_widths_fails():
    saved = ReplayBuffer(5, FIELDS)
    saved.add(rows([1, 2]))
    wider = ReplayBuffer(5, {**FIELDS, "obs": 3})
    with pytest.raises(ValueError, match="fields"):
        wider.load_state_dict(saved.state_dict())
    extra = ReplayBuffer(5, {**FIELDS, "base_action": 2})
    with pytest.raises(ValueError, match="fields"):
        extra.load_state_dict(saved.state_dict())
    assert len(wider) == 0 and len(extra) == 0


def test_capacity_must_be_positive():
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(0, FIELDS)


def test_loading_into_another_capacity_keeps_the_newest_rows_in_order():
    old = ReplayBuffer(5, {"obs": 1, "reward": 0})
    for ids in ([1.0, 2, 3, 4], [5.0, 6, 7]):  # wrapped: holds 3..7 with 6, 7 at the front
        old.add({"obs": torch.tensor(ids)[:, None], "reward": torch.tensor(ids)})
    bigger = ReplayBuffer(8, {"obs": 1, "reward": 0})
    bigger.load_state_dict(old.state_dict())
    bigger.add({"obs": torch.tensor([[8.0]]), "reward": torch.tensor([8.0])})
    assert len(bigger) == 6 and bigger.data["reward"][:6].tolist() == [3, 4, 5, 6, 7, 8]
    smaller = ReplayBuffer(3, {"obs": 1, "reward": 0})
    smaller.load_state_dict(old.state_dict())
    assert len(smaller) == 3 and sorted(smaller.data["reward"].tolist()) == [5, 6, 7]
    smaller.add({"obs": torch.tensor([[8.0]]), "reward": torch.tensor([8.0])})
    assert sorted(smaller.data["reward"].tolist()) == [6, 7, 8]  # the oldest (5) went first


def test_n_step_rows_sum_discounted_rewards_and_bootstrap_from_the_last_state():
    """Two envs, n = 3, gamma 0.5: env 0 runs on, env 1's episode ends at its second decision."""
    acc = NStepReturns(3, 0.5, num_envs=2)
    keys = ("next_obs", "terminated", "base_next")

    def decision(t, done1=False):
        f = torch.tensor([10.0 * t, 10.0 * t + 1])  # env 0, env 1
        return {"obs": f, "actor_out": f + 0.1, "base": f + 0.2, "reward": torch.tensor([t + 1.0, -(t + 1.0)]),
                "next_obs": f + 10, "base_next": f + 10.2, "terminated": torch.tensor([0.0, float(done1)])}

    assert acc.push(decision(0), keys, torch.tensor([False, False])) is None  # nothing complete yet
    out = acc.push(decision(1, done1=True), keys, torch.tensor([False, True]))
    # env 1 ended: its two pending rows, sums of 2 and 1 decisions, bootstrap from its last s'
    assert torch.equal(out["obs"], torch.tensor([1.0, 11.0]))
    assert torch.equal(out["reward"], torch.tensor([-1 - 0.5 * 2, -2.0]))
    assert torch.equal(out["discount"], torch.tensor([0.25, 0.5]))
    assert torch.equal(out["next_obs"], torch.tensor([21.0, 21.0])) and torch.equal(out["terminated"], torch.ones(2))
    assert torch.equal(out["base_next"], torch.tensor([21.2, 21.2])) and torch.equal(out["base"], torch.tensor([1.2, 11.2]))
    out = acc.push(decision(2), keys, torch.tensor([False, False]))
    # env 0's first row is complete: 1 + 0.5 * 2 + 0.25 * 3, s' after decision 2, its own s, actor_out and base
    assert torch.equal(out["obs"], torch.tensor([0.0])) and torch.equal(out["actor_out"], torch.tensor([0.1]))
    assert torch.equal(out["reward"], torch.tensor([2.75])) and torch.equal(out["discount"], torch.tensor([0.125]))
    assert torch.equal(out["next_obs"], torch.tensor([30.0])) and torch.equal(out["base"], torch.tensor([0.2]))
    out = acc.flush()  # a cut: env 0's decisions 1, 2 and env 1's new decision 2, not terminated
    assert torch.equal(out["obs"], torch.tensor([10.0, 20.0, 21.0]))
    assert torch.equal(out["reward"], torch.tensor([2 + 0.5 * 3, 3.0, -3.0]))
    assert torch.equal(out["discount"], torch.tensor([0.25, 0.5, 0.5]))
    assert torch.equal(out["next_obs"], torch.tensor([30.0, 30.0, 31.0])) and not out["terminated"].any()
    assert acc.flush() is None


def test_one_step_returns_leave_rows_as_they_are():
    acc = NStepReturns(1, 0.9, num_envs=2)
    r = rows([3, 4])
    out = acc.push(r, ("next_obs", "terminated"), torch.tensor([False, True]))
    assert all(torch.equal(out[k], r[k]) for k in r) and torch.allclose(out["discount"], torch.full((2,), 0.9))
