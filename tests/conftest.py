import os

# One torch thread unless the caller says otherwise, set before any test imports torch (and
# inherited by the CLI subprocesses tests start): the test models are tiny, and torch's default
# threads thrash a busy 2-core machine (measured: tests/methods 70 s -> 23 s).
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture(scope="session", autouse=True)
def _isolated_data_dir(tmp_path_factory):
    """Generated data goes to a temp dir, never to the user's cache."""
    path = tmp_path_factory.mktemp("bench_data")
    old = os.environ.get("BENCH_DATA")
    os.environ["BENCH_DATA"] = str(path)
    yield path
    if old is None:
        os.environ.pop("BENCH_DATA", None)
    else:
        os.environ["BENCH_DATA"] = old


def write_flat_npz(path, obs_dim, act_dim, lengths, seed=0, **extra):
    """A demo file in the D4RL/DAPG export layout the shared Adroit files use."""
    rng = np.random.default_rng(seed)
    n = int(sum(lengths))
    arrays = dict(
        observations=rng.normal(size=(n, obs_dim)).astype(np.float32),
        actions=rng.uniform(-1, 1, size=(n, act_dim)).astype(np.float32),
        rewards=rng.normal(size=n).astype(np.float32),
        episode_lengths=np.asarray(lengths, dtype=np.int64),
        **extra,
    )
    np.savez(path, **arrays)
    return arrays


@pytest.fixture(scope="session")
def stackcube_demos():
    """Three real motion-planning demos of StackCube, generated once per test session."""
    from tasks.demos import obtain

    return obtain("maniskill/StackCube", num=3, workers=2, progress=False)


def extended_weights(make, part: int, full: int):
    """The agent's weights after an engine run to ``part`` env steps and then, from its final
    checkpoint, to ``full``: equal to an uninterrupted ``full`` run's if resuming is exact.
    ``make(steps)`` builds an engine on one run directory."""
    import torch

    for steps in (part, full):
        engine = make(steps)
        engine.run()
        engine.close()
    return torch.cat([p.detach().flatten() for p in engine.agent.parameters()])
