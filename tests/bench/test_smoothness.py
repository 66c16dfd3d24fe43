"""`bench smoothness`: action differences by hand, and a real stored run rolled out again from
its checkpoint without writing to it (real Door env, tiny base)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from bench.smoothness import action_differences


def test_action_differences_by_hand():
    actions = np.array([[0.0, 1.0], [1.0, 1.0], [3.0, 1.0]])
    first, jerk = action_differences(actions)
    assert first == pytest.approx((1 + 0 + 4 + 0) / 4)  # differences (1, 0), (2, 0)
    assert jerk == pytest.approx((1 + 0) / 2)  # second difference (1, 0)
    assert np.isnan(action_differences(actions[:1])[0])


def test_jerk_vs_base_divides_by_the_bases_each_groups_runs_refined_on_their_own_seeds_episodes():
    import pandas as pd

    from bench.smoothness import summarise

    def rows(policy, base, seed, jerks):
        return [{"task": "t", "policy": policy, "base": base, "seed": seed, "success": 1.0, "length": 10,
                 "first_diff": 0.1, "jerk": j} for j in jerks]

    episodes = pd.DataFrame(rows("base (a)", "base (a)", 0, [1.0, 3.0]) + rows("base (a)", "base (a)", 3, [6.0])
                            + rows("base (b)", "base (b)", 5, [4.0])
                            + rows("m/mlp", "base (a)", 0, [4.0, 4.0]) + rows("m/mlp", "base (b)", 5, [10.0])
                            + rows("p/mlp", "base (a)", 3, [12.0]) + rows("q/mlp", "base (a)", 4, [5.0])
                            + rows("n/mlp", "base (c)", 1, [1.0]) + rows("sac/mlp", None, 2, [5.0])
                            + rows("v/mlp", "base (a)", 0, [2.0, 2.0, 80.0]))
    frame = summarise(episodes).set_index("policy")
    assert frame.loc["base (a)", "jerk_vs_base"] == frame.loc["base (b)", "jerk_vs_base"] == 1.0
    assert frame.loc["base (a)", "runs"] == 2 and frame.loc["base (a)", "episodes"] == 3  # two seeds' episodes
    # m's episodes: jerk mean 6, against its episodes' bases on seed 0 (2, 2) and seed 5 (4): mean 8/3
    assert frame.loc["m/mlp", "jerk_vs_base"] == pytest.approx(6 / (8 / 3))
    assert frame.loc["m/mlp", "runs"] == 2 and frame.loc["m/mlp", "episodes"] == 3
    # p ran on seed 3, whose base episodes have jerk 6 (not base (a)'s 10/3 over both seeds)
    assert frame.loc["p/mlp", "jerk_vs_base"] == pytest.approx(12 / 6)
    # the typical episode: m's median jerk 4 against its base's on the same episodes (1, 3, 4)
    assert frame.loc["m/mlp", "median_jerk"] == 4.0 and frame.loc["base (a)", "median_jerk"] == 3.0
    assert frame.loc["m/mlp", "median_vs_base"] == pytest.approx(4 / 3)
    assert frame.loc["base (a)", "median_vs_base"] == frame.loc["base (b)", "median_vs_base"] == 1.0
    # one violent episode carries the mean, not the median
    assert frame.loc["v/mlp", "jerk_vs_base"] == pytest.approx((2 + 2 + 80) / 3 / 2)
    assert frame.loc["v/mlp", "median_vs_base"] == 1.0
    assert np.isnan(frame.loc["q/mlp", "jerk_vs_base"])  # its base was not rolled out on seed 4's episodes
    assert np.isnan(frame.loc["n/mlp", "jerk_vs_base"])  # its base was never rolled out
    assert np.isnan(frame.loc["sac/mlp", "jerk_vs_base"])  # no base at all
    assert np.isnan(frame.loc["n/mlp", "median_vs_base"]) and np.isnan(frame.loc["sac/mlp", "median_vs_base"])


def test_a_stored_run_and_its_base_are_rolled_out_without_touching_the_run(tmp_path):
    from tests.methods.test_online import TINY, tiny_base

    out = tmp_path / "sweep" / "adroit/Door/policy_decorator/mlp/seed=0"
    sets = [arg for item in TINY for arg in ("--set", item)]
    ckpt = tiny_base(tmp_path)
    done = subprocess.run([sys.executable, "-m", "bench.cli", "train", "adroit/Door", "--method", "policy_decorator",
                           "--base", "mlp", "--base-ckpt", str(ckpt), "--steps", "600",
                           "--out", str(out), *sets], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-1500:]
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    result = subprocess.run([sys.executable, "-m", "bench.cli", "smoothness", str(tmp_path / "sweep"), "--episodes", "4",
                             "--json"], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-1500:]
    rows = {r["policy"]: r for r in json.loads(result.stdout)}
    assert len(rows) == 2 and "policy_decorator/mlp" in rows
    learned, base = rows["policy_decorator/mlp"], next(r for p, r in rows.items() if p.startswith("base"))
    assert learned["episodes"] == base["episodes"] == 4 and learned["runs"] == 1
    assert learned["jerk"] > 0 and base["jerk"] >= 0 and learned["jerk"] != base["jerk"]  # the residual moves it
    assert learned["jerk_vs_base"] == pytest.approx(learned["jerk"] / base["jerk"]) and base["jerk_vs_base"] == 1.0
    after = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    assert after.pop("smoothness.json") and after == before  # the run untouched, its rollouts kept beside it
    copy = out.parent / "seed=1"  # a done run whose checkpoints stayed on another machine, never rolled out: left out
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("checkpoints", "smoothness.json"))
    result = subprocess.run([sys.executable, "-m", "bench.cli", "smoothness", str(tmp_path / "sweep"), "--episodes", "4",
                             "--json"], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-1500:]
    assert json.loads(result.stdout) == list(rows.values())
    assert f"skipped {copy}: no checkpoint to roll out" in result.stderr
    with open(ckpt, "ab") as f:  # other weights at the same path (the base retrained elsewhere)
        f.write(b"\0")
    result = subprocess.run([sys.executable, "-m", "bench.cli", "smoothness", str(tmp_path / "sweep"), "--episodes", "4",
                             "--rerun"], capture_output=True, text=True)
    assert result.returncode != 0 and "nothing under" in result.stderr
    assert "is not the one it ran with (sha256" in result.stderr
    assert "Traceback" not in result.stderr


def test_a_runs_recorded_rollouts_serve_where_its_checkpoint_is_gone(tmp_path):
    from tests.methods.test_online import TINY, tiny_base

    root = tmp_path / "sweep"
    out = root / "adroit/Door/policy_decorator/mlp/seed=0"
    sets = [arg for item in TINY for arg in ("--set", item)]
    done = subprocess.run([sys.executable, "-m", "bench.cli", "train", "adroit/Door", "--method", "policy_decorator",
                           "--base", "mlp", "--base-ckpt", str(tiny_base(tmp_path)), "--steps", "400",
                           "--out", str(out), *sets], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-1500:]

    def smoothness(*extra):
        return subprocess.run([sys.executable, "-m", "bench.cli", "smoothness", str(root), "--json", *extra],
                              capture_output=True, text=True)

    rolled = smoothness("--episodes", "4")
    assert rolled.returncode == 0, rolled.stderr[-1500:]
    record = json.loads((out / "smoothness.json").read_text())
    assert (record["episodes"], record["env_step"], len(record["policy"]), len(record["base"]["rows"])) == (4, 400, 4, 4)
    shutil.rmtree(out / "checkpoints")  # the run's checkpoints stayed on another machine; its record came with it
    again = smoothness("--episodes", "4")
    assert again.returncode == 0 and json.loads(again.stdout) == json.loads(rolled.stdout)
    assert "(recorded)" in again.stderr
    shutil.copytree(out, out.parent / "seed=1")  # two records holding the same base: its rows count once
    pooled = {r["policy"]: r["episodes"] for r in json.loads(smoothness("--episodes", "4").stdout)}
    assert sorted(pooled.values()) == [4, 8] and pooled["policy_decorator/mlp"] == 8
    other = smoothness("--episodes", "3")  # the records hold 4 episodes, and nothing is here to roll out 3
    assert other.returncode != 0 and "no checkpoint to roll out" in other.stderr
    assert "Traceback" not in other.stderr


def test_the_base_row_is_the_checkpoints_base_even_from_a_fish_run_whose_step_0_is_vinn(tmp_path):
    from tests.conftest import write_flat_npz
    from tests.methods.test_online import TINY, tiny_base

    ckpt, demos = tiny_base(tmp_path), tmp_path / "demos.npz"
    write_flat_npz(demos, 39, 28, [30, 30])  # Door's observation and action widths
    sets = [arg for item in TINY for arg in ("--set", item)]
    bases = {}
    for method in ("policy_decorator", "fish"):
        root = tmp_path / method
        done = subprocess.run([sys.executable, "-m", "bench.cli", "train", "adroit/Door", "--method", method, "--base",
                               "mlp", "--base-ckpt", str(ckpt), "--demos", str(demos), "--steps", "400",
                               "--out", str(root / "adroit/Door" / method / "mlp/seed=0"), *sets],
                              capture_output=True, text=True)
        assert done.returncode == 0, done.stderr[-1500:]
        result = subprocess.run([sys.executable, "-m", "bench.cli", "smoothness", str(root), "--episodes", "4",
                                 "--json"], capture_output=True, text=True)
        assert result.returncode == 0, result.stderr[-1500:]
        bases[method] = next(r for r in json.loads(result.stdout) if r["policy"].startswith("base"))
    # the same checkpoint on the same fixed seeds: the same base, not FISH's nearest-neighbour policy
    assert bases["fish"] == bases["policy_decorator"]


def test_each_seeds_runs_meet_the_base_on_their_own_episodes_rolled_out_without_their_checkpoint(tmp_path):
    from tests.methods.test_online import TINY, tiny_base

    root, ckpt = tmp_path / "sweep", tiny_base(tmp_path)
    sets = [arg for item in TINY for arg in ("--set", item)]
    for seed in (0, 1):
        done = subprocess.run([sys.executable, "-m", "bench.cli", "train", "adroit/Door", "--method", "policy_decorator",
                               "--base", "mlp", "--base-ckpt", str(ckpt), "--steps", "400", "--seed", str(seed),
                               "--out", str(root / f"adroit/Door/policy_decorator/mlp/seed={seed}"), *sets],
                              capture_output=True, text=True)
        assert done.returncode == 0, done.stderr[-1500:]

    def smoothness():
        result = subprocess.run([sys.executable, "-m", "bench.cli", "smoothness", str(root), "--episodes", "4", "--json"],
                                capture_output=True, text=True)
        assert result.returncode == 0, result.stderr[-1500:]
        return {r["policy"]: r for r in json.loads(result.stdout)}, result.stderr

    rows, _ = smoothness()
    base = next(r for p, r in rows.items() if p.startswith("base"))
    assert (base["runs"], base["episodes"]) == (2, 8)  # the base alone on each seed's episodes
    one = root / "adroit/Door/policy_decorator/mlp/seed=1"
    record = json.loads((one / "smoothness.json").read_text())
    zero = json.loads((one.parent / "seed=0/smoothness.json").read_text())
    assert record["base"]["label"] == zero["base"]["label"] and record["base"]["rows"] != zero["base"]["rows"]
    rolled_with_the_policy = record.pop("base")
    (one / "smoothness.json").write_text(json.dumps(record))
    shutil.rmtree(one / "checkpoints")  # the policy's rollouts recorded, its checkpoint elsewhere; the base is here
    again, log = smoothness()
    assert again == rows and "on seed 1's episodes" in log
    assert json.loads((one / "smoothness.json").read_text())["base"] == rolled_with_the_policy
