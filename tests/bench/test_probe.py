"""The robustness probe on a real Adroit Pen base trained in a few seconds."""

from pathlib import Path

import pytest

from bench.probe import parse_sizes, probe_base, render_probe
from methods.base.frozen import load_frozen_policy
from methods.evaluation import evaluate
from tasks.envs import make_vec_env
from tasks.errors import BenchError

PEN_DEMOS = Path(__file__).resolve().parents[3] / "shared" / "data" / "adroit" / "pen_expert_25.npz"
TINY = ["optim.steps=250", "eval.every=250", "eval.episodes=2", "eval.final_episodes=2", "eval.envs=2",
        "model.hidden=64", "model.layers=2"]


@pytest.fixture(scope="module")
def pen_base():
    if not PEN_DEMOS.is_file():
        pytest.skip(f"needs the shared Adroit demos at {PEN_DEMOS}")
    from bench.bases import obtain_base

    result, _ = obtain_base("adroit/Pen", "mlp", overrides=TINY, demos_path=str(PEN_DEMOS), progress=False)
    return result.checkpoint


def test_probe_rows_clean_is_a_plain_evaluation_and_offsets_hurt(pen_base):
    rows = probe_base("adroit/Pen", "mlp", pen_base, noise=(0.0, 0.05), offsets=(1.0,), episodes=10, seed=3,
                      num_envs=5)
    assert [(r["perturbation"], r["size"]) for r in rows] == [("none", 0.0), ("noise", 0.05), ("offset", 1.0),
                                                               ("offset", -1.0)]
    assert all(r["episodes"] == 10 and r["rollout_mode"] == "eval" for r in rows)
    policy = load_frozen_policy(pen_base, 5, task_id="adroit/Pen", seed=3)
    with make_vec_env("adroit/Pen", 5, seed=3) as env:
        plain = evaluate(env, policy.act, policy.reset, 10, seed=3)
    clean = rows[0]
    assert (clean["success"], clean["return"], clean["length"]) == (plain.success_once, plain.mean_return,
                                                                   plain.mean_length)
    assert clean["success"] > 0, "the tiny base should solve some episodes, or the offset check is vacuous"
    # all actions at +1 fail; at -1 one of these Pen starts still succeeds (as with no action at all)
    assert rows[2]["success"] < clean["success"] and rows[3]["success"] <= clean["success"]
    table = render_probe(rows)
    assert table.count("\n") == 6 and "| offset | +1 |" in table and "| noise | 0.05 |" in table


def test_probe_rejects_bad_requests_in_one_line(pen_base):
    with pytest.raises(BenchError, match="is a mlp, not bet"):
        probe_base("adroit/Pen", "bet", pen_base, episodes=1)
    with pytest.raises(BenchError, match="needs a base with dropout"):
        probe_base("adroit/Pen", "mlp", pen_base, episodes=1, rollout_mode="dropout")
    with pytest.raises(BenchError, match="trained on adroit/Pen, not adroit/Door"):
        probe_base("adroit/Door", None, pen_base, episodes=1)
    with pytest.raises(BenchError, match=">= 0"):
        probe_base("adroit/Pen", None, pen_base, offsets=(-0.1,), episodes=1)
    assert parse_sizes("0.01, 0.05,") == (0.01, 0.05)
    with pytest.raises(BenchError, match="comma-separated"):
        parse_sizes("0.01;0.05")
