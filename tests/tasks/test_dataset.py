"""The dataset type and its file formats, on files the tests write."""

import h5py
import numpy as np
import pytest

from tasks.dataset import DemoDataset, Episode
from tasks.demos import obtain
from tasks.errors import BenchError
from tasks.registry import get_task
from tests.conftest import write_flat_npz


def test_flat_npz_in_the_shared_adroit_layout(tmp_path):
    arrays = write_flat_npz(tmp_path / "door.npz", 39, 28, [5, 7, 3])
    data = DemoDataset.load(tmp_path / "door.npz").validate_for(get_task("adroit/Door"))
    assert [len(e) for e in data.episodes] == [5, 7, 3] and data.num_steps == 15
    np.testing.assert_array_equal(data.episodes[1].actions, arrays["actions"][5:12])
    assert data.success_rate is None, "the file records no success"
    np.testing.assert_allclose(data.stats.obs_mean, arrays["observations"].mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(data.stats.act_std, arrays["actions"].std(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(data.stats.act_max, arrays["actions"].max(0))


def test_npz_round_trip_keeps_everything(tmp_path):
    rng = np.random.default_rng(1)
    episodes = [Episode(rng.normal(size=(n, 4)).astype(np.float32), rng.uniform(-1, 1, (n, 2)).astype(np.float32),
                        np.zeros(n, np.float32), np.arange(n) == n - 1, rng.normal(size=4).astype(np.float32), seed=n)
                for n in (3, 6)]
    original = DemoDataset(episodes, {"task": "x"})
    loaded = DemoDataset.load(original.save(tmp_path / "sub" / "d.npz"))
    assert loaded.meta["task"] == "x" and loaded.success_rate == 1.0
    for a, b in zip(original.episodes, loaded.episodes):
        np.testing.assert_array_equal(a.observations, b.observations)
        np.testing.assert_array_equal(a.final_observation, b.final_observation)
        np.testing.assert_array_equal(a.success, b.success)
        assert a.seed == b.seed
    assert not list((tmp_path / "sub").glob("*.tmp")), "no temp files left behind"


def test_wrong_dims_for_the_task_is_one_line(tmp_path):
    write_flat_npz(tmp_path / "bad.npz", 40, 28, [4])
    with pytest.raises(BenchError) as info:
        obtain("adroit/Door", from_path=tmp_path / "bad.npz")
    assert "40-dim" in str(info.value) and "39" in str(info.value) and "\n" not in str(info.value)


def test_inconsistent_lengths_and_missing_keys(tmp_path):
    write_flat_npz(tmp_path / "lengths.npz", 39, 28, [4])
    data = dict(np.load(tmp_path / "lengths.npz"))
    data["episode_lengths"] = np.array([10])
    np.savez(tmp_path / "lengths.npz", **data)
    with pytest.raises(BenchError, match="sum to 10"):
        DemoDataset.load(tmp_path / "lengths.npz")
    np.savez(tmp_path / "nokeys.npz", observations=np.zeros((3, 2)))
    with pytest.raises(BenchError, match="lacks"):
        DemoDataset.load(tmp_path / "nokeys.npz")


def test_corrupt_files_are_one_line_errors(tmp_path):
    write_flat_npz(tmp_path / "ok.npz", 39, 28, [4])
    (tmp_path / "cut.npz").write_bytes((tmp_path / "ok.npz").read_bytes()[:200])
    with pytest.raises(BenchError, match="not a valid .npz"):
        DemoDataset.load(tmp_path / "cut.npz")
    with h5py.File(tmp_path / "ok.h5", "w") as f:
        f["observations"] = np.zeros((50, 39))
        f["actions"] = np.zeros((50, 28))
        f["timeouts"] = np.zeros(50, bool)
    (tmp_path / "cut.h5").write_bytes((tmp_path / "ok.h5").read_bytes()[:1000])
    with pytest.raises(BenchError, match="truncated") as info:
        DemoDataset.load(tmp_path / "cut.h5")
    assert "\n" not in str(info.value)
    with pytest.raises(BenchError, match="not found"):
        DemoDataset.load(tmp_path / "missing.npz")
    (tmp_path / "x.csv").write_text("1,2")
    with pytest.raises(BenchError, match="unsupported"):
        DemoDataset.load(tmp_path / "x.csv")


def test_d4rl_style_hdf5_splits_on_terminals_and_timeouts(tmp_path):
    n = 12
    with h5py.File(tmp_path / "d4rl.hdf5", "w") as f:
        f["observations"] = np.arange(n * 39, dtype=np.float32).reshape(n, 39)
        f["actions"] = np.zeros((n, 28), np.float32)
        f["rewards"] = np.ones(n)
        f["terminals"] = np.isin(np.arange(n), [2])
        f["timeouts"] = np.isin(np.arange(n), [7])
    data = DemoDataset.load(tmp_path / "d4rl.hdf5").validate_for(get_task("adroit/Door"))
    assert [len(e) for e in data.episodes] == [3, 5, 4]
    assert data.episodes[1].observations[0, 0] == 3 * 39


def test_maniskill_trajectory_hdf5(tmp_path):
    import json

    with h5py.File(tmp_path / "t.h5", "w") as f:
        for i, n in enumerate((4, 6)):
            g = f.create_group(f"traj_{i}")
            g["obs"] = np.full((n + 1, 48), i, np.float32)
            g["actions"] = np.zeros((n, 4), np.float32)
            g["success"] = np.arange(n) == n - 1
    (tmp_path / "t.json").write_text(json.dumps({"episodes": [
        {"episode_id": 0, "reset_kwargs": {"seed": 11}}, {"episode_id": 1, "episode_seed": 12}]}))
    data = DemoDataset.load(tmp_path / "t.h5").validate_for(get_task("maniskill/StackCube"))
    assert [len(e) for e in data.episodes] == [4, 6] and [e.seed for e in data.episodes] == [11, 12]
    assert data.success_rate == 1.0 and data.episodes[1].final_observation[0] == 1
