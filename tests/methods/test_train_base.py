"""`bench train-base` end to end on a real Adroit env with a tiny budget."""

import json
from pathlib import Path

import pytest

from bench.bases import checkpoint_near, run_key
from bench.cli import main
from methods.base.frozen import load_frozen_policy
from methods.base.train import resolve_config
from tasks.registry import get_task
from tests.conftest import write_flat_npz

TINY = ["--set", "optim.steps=20", "--set", "eval.every=10", "--set", "eval.episodes=2",
        "--set", "eval.final_episodes=3", "--set", "eval.envs=2"]


@pytest.fixture(scope="module")
def door_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("demos") / "door.npz"
    write_flat_npz(path, 39, 28, [40, 30, 50])
    return path


def train(capsys, door_file, *extra):
    code = main(["train-base", "adroit/Door", "--arch", "mlp", "--demos", str(door_file), "--json", *TINY, *extra])
    assert code == 0
    return json.loads(capsys.readouterr().out)


def test_train_base_writes_a_selected_checkpoint_and_is_cached(capsys, door_file, tmp_path):
    first = train(capsys, door_file)
    assert not first["cached"] and first["steps"] == 20 and first["eval_episodes"] == 3
    run = json.loads(open(first["run_dir"] + "/result.json").read())
    assert [e["step"] for e in run["evals"]] == [10, 20]
    assert all(e["episodes"] == 2 for e in run["evals"])
    best = max(e["success_once"] for e in run["evals"])
    best_step = min(e["step"] for e in run["evals"] if e["success_once"] == best)  # first maximum
    assert (run["best_eval_success"], first["best_step"]) == (best, best_step)
    assert Path(first["checkpoint"]).read_bytes() == (
        Path(first["run_dir"]) / "checkpoints" / f"step{best_step}.pt").read_bytes()
    policy = load_frozen_policy(first["checkpoint"], num_envs=2, task_id="adroit/Door", expect_dims=(39, 28))
    assert policy.chunk_len == 1
    again = train(capsys, door_file)
    assert again["cached"] and again["checkpoint"] == first["checkpoint"]
    other_seed = train(capsys, door_file, "--seed", "1")
    assert other_seed["run_dir"] != first["run_dir"]
    weak = train(capsys, door_file, "--target-success", "0.0")
    lowest = min(run["evals"], key=lambda e: (e["success_once"], e["step"]))
    assert weak["cached"] and (weak["checkpoint_step"], weak["checkpoint_eval_success"]) == (
        lowest["step"], lowest["success_once"])
    assert weak["checkpoint"] == str(Path(first["run_dir"]) / "checkpoints" / lowest["checkpoint"])
    assert load_frozen_policy(weak["checkpoint"], num_envs=1, task_id="adroit/Door").chunk_len == 1


def test_a_bet_selected_with_dropout_on_records_the_mode_its_checkpoints_prefer(capsys, door_file):
    bet = ["--arch", "bet", "--set", "model.layers=1", "--set", "model.context=3"]
    dropout = train(capsys, door_file, *bet, "--set", "eval.rollout_mode=dropout")
    plain = train(capsys, door_file, *bet)
    assert dropout["run_dir"] != plain["run_dir"]
    chosen = load_frozen_policy(dropout["checkpoint"], num_envs=2, task_id="adroit/Door")
    assert chosen.rollout_mode == "dropout" and chosen.stochastic  # online runs and the probe act so by default
    assert load_frozen_policy(plain["checkpoint"], num_envs=2, task_id="adroit/Door").rollout_mode == "eval"
    assert main(["train-base", "adroit/Door", "--arch", "mlp", "--demos", str(door_file),
                 "--set", "eval.rollout_mode=dropout"]) == 2  # an MLP has no dropout: one line, no training
    assert "needs a base with dropout" in capsys.readouterr().err


def test_options_added_later_keep_the_cache_keys_of_earlier_bases():
    spec = get_task("adroit/Door")
    # keys computed by the code before eval.rollout_mode and optim.obs_noise existed
    assert run_key(spec, resolve_config("bet", spec, "quick", [], 0), "0" * 16) == "729271666d19"
    assert run_key(spec, resolve_config("mlp", spec, "quick", ["optim.steps=20"], 0), "0" * 16) == "5c01315dfabd"
    assert run_key(spec, resolve_config("mlp", spec, "quick", ["optim.steps=20", "optim.obs_noise=0"], 0),
                   "0" * 16) == "5c01315dfabd"
    assert run_key(spec, resolve_config("bet", spec, "quick", ["eval.rollout_mode=dropout"], 0), "0" * 16) != "729271666d19"
    assert run_key(spec, resolve_config("mlp", spec, "quick", ["optim.steps=20", "optim.obs_noise=0.1"], 0),
                   "0" * 16) != "5c01315dfabd"


def test_observation_noise_changes_the_trained_weights(capsys, door_file):
    import torch

    plain = train(capsys, door_file)
    noisy = train(capsys, door_file, "--set", "optim.obs_noise=0.3")
    assert noisy["run_dir"] != plain["run_dir"]
    w = [torch.load(r["run_dir"] + "/checkpoints/step20.pt", weights_only=True)["state_dict"] for r in (plain, noisy)]
    assert any(not torch.equal(w[0][k], w[1][k]) for k in w[0])
    assert main(["train-base", "adroit/Door", "--arch", "mlp", "--demos", str(door_file),
                 "--set", "optim.obs_noise=-1"]) == 2
    assert "optim.obs_noise and optim.obs_std_floor must be >= 0" in capsys.readouterr().err


def test_the_observation_std_floor_is_stored_with_the_checkpoint(capsys, door_file):
    import numpy as np

    plain = train(capsys, door_file)
    floored = train(capsys, door_file, "--set", "optim.obs_std_floor=1.0")
    assert floored["run_dir"] != plain["run_dir"]
    std = {name: load_frozen_policy(r["checkpoint"], num_envs=1, task_id="adroit/Door").norm.obs_std.numpy()
           for name, r in (("plain", plain), ("floored", floored))}
    assert std["plain"].min() < 1.0 < std["plain"].max()  # dims below the floor are raised, the others kept
    np.testing.assert_allclose(std["floored"], np.maximum(std["plain"], 1.0), rtol=1e-6)
    spec = get_task("adroit/Door")
    assert run_key(spec, resolve_config("mlp", spec, "quick", ["optim.steps=20", "optim.obs_std_floor=0"], 0),
                   "0" * 16) == "5c01315dfabd"
    assert main(["train-base", "adroit/Door", "--arch", "mlp", "--demos", str(door_file),
                 "--set", "optim.obs_std_floor=-0.1"]) == 2
    assert "optim.obs_std_floor must be >= 0" in capsys.readouterr().err


def test_raw_observations_store_the_identity_scaling_with_the_checkpoint(capsys, door_file):
    import numpy as np

    plain = train(capsys, door_file)
    raw = train(capsys, door_file, "--set", "optim.obs_zscore=False")
    assert raw["run_dir"] != plain["run_dir"]
    norms = {name: load_frozen_policy(r["checkpoint"], num_envs=1, task_id="adroit/Door").norm
             for name, r in (("plain", plain), ("raw", raw))}
    assert np.abs(norms["plain"].obs_mean.numpy()).max() > 0.1
    np.testing.assert_array_equal(norms["raw"].obs_mean.numpy(), 0.0)
    np.testing.assert_array_equal(norms["raw"].obs_std.numpy(), 1.0)
    np.testing.assert_array_equal(norms["raw"].act_center.numpy(), norms["plain"].act_center.numpy())  # actions as before
    spec = get_task("adroit/Door")
    assert run_key(spec, resolve_config("mlp", spec, "quick", ["optim.steps=20", "optim.obs_zscore=True"], 0),
                   "0" * 16) == "5c01315dfabd"  # the default keeps the keys of bases cached before the option
    assert main(["train-base", "adroit/Door", "--arch", "mlp", "--demos", str(door_file),
                 "--set", "optim.obs_zscore=False", "--set", "optim.obs_std_floor=1.0"]) == 2
    assert "optim.obs_std_floor applies to z-scored observations" in capsys.readouterr().err


def test_checkpoint_near_takes_the_closest_success_and_the_earliest_on_a_tie(tmp_path):
    evals = [{"step": s, "success_once": v, "checkpoint": f"step{s}.pt"}
             for s, v in [(10, 0.25), (20, 0.75), (30, 0.5), (40, 0.75), (50, 1.0)]]
    (tmp_path / "result.json").write_text(json.dumps({"evals": evals}))
    chosen = {t: checkpoint_near(tmp_path, t) for t in (0.0, 0.3, 0.5, 0.625, 0.8, 1.0)}
    assert {t: c[1]["step"] for t, c in chosen.items()} == {0.0: 10, 0.3: 10, 0.5: 30, 0.625: 20, 0.8: 20,
                                                            1.0: 50}
    assert chosen[0.8][0] == tmp_path / "checkpoints" / "step20.pt"


def test_bad_overrides_fail_before_any_work(capsys, door_file):
    assert main(["train-base", "adroit/Door", "--arch", "mlp", "--demos", str(door_file),
                 "--set", "optim.stepz=3"]) == 2
    err = capsys.readouterr().err
    assert "did you mean 'optim.steps'" in err and err.count("\n") == 1
    assert main(["train-base", "adroit/Door", "--arch", "mlp", "--demos", str(door_file),
                 "--set", "optim.steps=0"]) == 2
    assert main(["train-base", "adroit/Pen", "--arch", "mlp", "--demos", str(door_file)]) == 2
    assert "does not match adroit/Pen" in capsys.readouterr().err
    assert main(["train-base", "adroit/Door", "--arch", "mlp", "--demos", str(door_file), "--threads", "0"]) == 2
    assert capsys.readouterr().err == "bench: error: --threads must be >= 1, got 0\n"


def test_threads_set_torch_and_leave_the_cache_key_alone(capsys, door_file):
    import torch

    before = torch.get_num_threads()
    try:
        plain = train(capsys, door_file)
        one = train(capsys, door_file, "--threads", "1")
        assert torch.get_num_threads() == 1 and one["cached"] and one["run_dir"] == plain["run_dir"]
    finally:
        torch.set_num_threads(before)


@pytest.mark.slow
def test_training_is_deterministic_for_a_seed(capsys, door_file):
    import torch

    first = train(capsys, door_file, "--arch", "bet", "--set", "model.layers=1", "--set", "model.context=3")
    state = torch.load(first["checkpoint"], weights_only=True)["state_dict"]
    again = train(capsys, door_file, "--arch", "bet", "--set", "model.layers=1", "--set", "model.context=3",
                  "--force")
    assert again["checkpoint"] == first["checkpoint"] and not again["cached"]
    state_again = torch.load(again["checkpoint"], weights_only=True)["state_dict"]
    assert len(state) > 10 and state.keys() == state_again.keys()
    assert all(torch.equal(state[k], state_again[k]) for k in state)
    assert again["best_eval_success"] == first["best_eval_success"]


def test_two_processes_asking_for_one_base_train_it_once_and_a_stale_partial_is_cleaned(door_file, tmp_path):
    import os
    import subprocess
    import sys

    env = dict(os.environ, BENCH_DATA=str(tmp_path / "data"))
    command = [sys.executable, "-m", "bench.cli", "train-base", "adroit/Door", "--arch", "mlp", "--demos",
               str(door_file), "--json", *TINY, "--set", "optim.steps=60", "--set", "eval.every=30"]
    spec = get_task("adroit/Door")
    from bench.bases import dataset_fingerprint
    from tasks.demos import obtain

    key = run_key(spec, resolve_config("mlp", spec, "quick", ["optim.steps=60", "eval.every=30", "eval.episodes=2",
                                                              "eval.final_episodes=3", "eval.envs=2"], 0),
                  dataset_fingerprint(obtain(spec, from_path=door_file).dataset))
    store = tmp_path / "data" / "base" / "adroit" / "Door" / "mlp"
    (store / f"{key}.partial").mkdir(parents=True)
    (store / f"{key}.partial" / "junk").write_text("a killed trainer's")
    procs = [subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    outs = [p.communicate(timeout=600) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [err[-500:] for _, err in outs]
    results = [json.loads(out) for out, _ in outs]
    assert results[0]["checkpoint"] == results[1]["checkpoint"] and Path(results[0]["run_dir"]).name == key
    assert sorted(r["cached"] for r in results) == [False, True]  # trained once, found once
    assert sum("waiting for it" in err for _, err in outs) == 1
    assert not (store / f"{key}.partial").exists() and not (store / key / "junk").exists()
