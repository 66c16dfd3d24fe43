"""Every pinned dependency imports, at versions that work together."""

import importlib

import pytest

MODULES = ["torch", "numpy", "pandas", "scipy", "mani_skill", "sapien", "mplib", "gymnasium",
           "gymnasium_robotics", "mujoco", "stable_baselines3", "rliable", "submitit",
           "matplotlib", "h5py", "minari", "tqdm", "platformdirs", "bench", "methods", "tasks"]


@pytest.mark.parametrize("name", MODULES)
def test_imports(name):
    importlib.import_module(name)


def test_version_pins_hold():
    import numpy
    import pandas

    assert int(numpy.__version__.split(".")[0]) < 2, "mplib's planner segfaults under numpy 2"
    assert int(pandas.__version__.split(".")[0]) < 3, "rliable (arch) breaks under pandas 3"


def test_rliable_works_under_these_pins():
    # rliable imports arch lazily in places; run a real interval estimate.
    import numpy as np
    from rliable import library as rly
    from rliable import metrics

    np.random.seed(0)
    scores = {"a": np.random.default_rng(0).uniform(size=(10, 2))}
    point, ci = rly.get_interval_estimates(
        scores, lambda x: np.array([metrics.aggregate_iqm(x)]), reps=200)
    assert ci["a"].shape == (2, 1) and ci["a"][0, 0] <= point["a"][0] <= ci["a"][1, 0]
