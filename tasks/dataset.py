"""One in-memory dataset type for demonstrations from every source, and its file formats.

A ``DemoDataset`` is a list of episodes (observations aligned with actions, rewards, per-step
success when the source records it, the final observation when known) plus normalisation
statistics. It is read from and written to:
- ``.npz``: ``observations (N, D), actions (N, A), rewards (N,), episode_lengths (E,)``, the
  layout of D4RL/DAPG exports; optionally ``success (N,)``, ``final_observations (E, D)``,
  ``seeds (E,)`` and ``meta`` (a JSON string). This is also the cache format.
- HDF5: ManiSkill trajectory files (groups ``traj_<i>`` with ``obs (L+1, D)``, ``actions``,
  ``success``) and flat D4RL-style files (``observations, actions, rewards`` split by
  ``episode_lengths`` or by ``terminals | timeouts``).
"""

from __future__ import annotations

import json
import os
import tempfile
import zipfile
from dataclasses import asdict, dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from tasks.errors import BenchError
from tasks.registry import TaskSpec


@dataclass
class Episode:
    """One demonstration. ``observations[t]`` is the observation ``actions[t]`` was taken at
    (and ``images[t]``, (T, H, W, 3) uint8, its camera frame, in image demos)."""

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    success: np.ndarray | None = None
    final_observation: np.ndarray | None = None
    seed: int | None = None
    images: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.actions)

    @property
    def succeeded(self) -> bool | None:
        return None if self.success is None else bool(self.success.any())


@dataclass(frozen=True)
class NormStats:
    """Per-dimension statistics over all steps of a dataset (for observation/action scaling)."""

    obs_mean: np.ndarray
    obs_std: np.ndarray
    act_mean: np.ndarray
    act_std: np.ndarray
    act_min: np.ndarray
    act_max: np.ndarray

    def to_dict(self) -> dict[str, list[float]]:
        return {k: np.asarray(v).tolist() for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> NormStats:
        return cls(**{k: np.asarray(v, dtype=np.float32) for k, v in d.items()})


@dataclass
class DemoDataset:
    episodes: list[Episode]
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        if not self.episodes:
            raise BenchError("dataset has no episodes")

    @property
    def num_episodes(self) -> int:
        return len(self.episodes)

    @property
    def num_steps(self) -> int:
        return sum(len(e) for e in self.episodes)

    @property
    def obs_dim(self) -> int:
        return self.episodes[0].observations.shape[1]

    @property
    def act_dim(self) -> int:
        return self.episodes[0].actions.shape[1]

    @property
    def success_rate(self) -> float | None:
        """Fraction of episodes that succeed at some step; None if the source has no success."""
        flags = [e.succeeded for e in self.episodes]
        return None if any(f is None for f in flags) else float(np.mean(flags))

    @cached_property
    def stats(self) -> NormStats:
        obs = np.concatenate([e.observations for e in self.episodes]).astype(np.float64)
        act = np.concatenate([e.actions for e in self.episodes]).astype(np.float64)
        f32 = np.float32
        return NormStats(
            obs_mean=obs.mean(0).astype(f32), obs_std=obs.std(0).astype(f32),
            act_mean=act.mean(0).astype(f32), act_std=act.std(0).astype(f32),
            act_min=act.min(0).astype(f32), act_max=act.max(0).astype(f32),
        )

    def validate_for(self, spec: TaskSpec, source: str = "dataset") -> DemoDataset:
        """Raise a one-line BenchError if the data does not fit ``spec``."""
        if (self.obs_dim, self.act_dim) != (spec.obs_dim, spec.act_dim):
            raise BenchError(
                f"{source} does not match {spec.id}: observations {self.obs_dim}-dim and actions "
                f"{self.act_dim}-dim, the task has {spec.obs_dim} and {spec.act_dim}")
        bad = [i for i, e in enumerate(self.episodes) if not np.isfinite(e.observations).all()
               or not np.isfinite(e.actions).all()]
        if bad:
            raise BenchError(f"{source}: episodes {bad[:5]} contain NaN or inf")
        return self

    def summary(self) -> dict:
        lengths = [len(e) for e in self.episodes]
        return {"episodes": self.num_episodes, "steps": self.num_steps,
                "success_rate": self.success_rate, "obs_dim": self.obs_dim,
                "act_dim": self.act_dim, "mean_length": float(np.mean(lengths))}

    # ---- files -------------------------------------------------------------------------------

    def save(self, path: str | os.PathLike) -> Path:
        """Write the ``.npz`` format atomically (a temp file in the same folder, then rename)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {
            "observations": np.concatenate([e.observations for e in self.episodes]).astype(np.float32),
            "actions": np.concatenate([e.actions for e in self.episodes]).astype(np.float32),
            "rewards": np.concatenate([e.rewards for e in self.episodes]).astype(np.float32),
            "episode_lengths": np.array([len(e) for e in self.episodes], dtype=np.int64),
            "meta": np.array(json.dumps(self.meta)),
        }
        if all(e.success is not None for e in self.episodes):
            arrays["success"] = np.concatenate([e.success for e in self.episodes]).astype(bool)
        if all(e.final_observation is not None for e in self.episodes):
            arrays["final_observations"] = np.stack([e.final_observation for e in self.episodes]).astype(np.float32)
        if all(e.seed is not None for e in self.episodes):
            arrays["seeds"] = np.array([e.seed for e in self.episodes], dtype=np.int64)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez(f, **arrays)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> DemoDataset:
        """Read ``.npz`` or HDF5 (``.h5``/``.hdf5``); corrupt or odd files raise BenchError."""
        path = Path(path)
        if not path.is_file():
            raise BenchError(f"demonstration file not found: {path}")
        suffix = path.suffix.lower()
        if suffix == ".npz":
            return _load_npz(path)
        if suffix in (".h5", ".hdf5"):
            return _load_hdf5(path)
        raise BenchError(f"unsupported demonstration file {path.name}: use .npz, .h5 or .hdf5")


def split_flat(arrays: dict[str, np.ndarray], lengths: np.ndarray, source: str) -> list[Episode]:
    """Cut flat per-step arrays into episodes of the given lengths."""
    obs, act = arrays["observations"], arrays["actions"]
    n = len(act)
    if obs.ndim != 2 or act.ndim != 2 or len(obs) != n:
        raise BenchError(f"{source}: observations {obs.shape} and actions {act.shape} must be "
                         "2-D with one row per step")
    if lengths.sum() != n or (lengths <= 0).any():
        raise BenchError(f"{source}: episode_lengths sum to {int(lengths.sum())}, but there are {n} steps")
    rewards = arrays.get("rewards")
    rewards = np.zeros(n, np.float32) if rewards is None else rewards.reshape(-1).astype(np.float32)
    success = arrays.get("success")
    finals, seeds = arrays.get("final_observations"), arrays.get("seeds")
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    episodes = []
    for k, (s, length) in enumerate(zip(starts, lengths)):
        sl = slice(s, s + length)
        episodes.append(Episode(
            observations=obs[sl].astype(np.float32), actions=act[sl].astype(np.float32),
            rewards=rewards[sl], success=None if success is None else success[sl].astype(bool),
            final_observation=None if finals is None else finals[k].astype(np.float32),
            seed=None if seeds is None else int(seeds[k]),
        ))
    return episodes


def _load_npz(path: Path) -> DemoDataset:
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as error:
        raise BenchError(f"cannot read {path}: not a valid .npz file ({error})") from None
    missing = {"observations", "actions", "episode_lengths"} - set(arrays)
    if missing:
        raise BenchError(f"{path} lacks {sorted(missing)}; an .npz needs observations, actions, "
                         "episode_lengths (rewards optional)")
    meta = json.loads(str(arrays.pop("meta"))) if "meta" in arrays else {}
    meta.setdefault("source", str(path))
    lengths = arrays["episode_lengths"].astype(np.int64).reshape(-1)
    return DemoDataset(split_flat(arrays, lengths, str(path)), meta)


def _load_hdf5(path: Path) -> DemoDataset:
    import h5py

    try:
        with h5py.File(path, "r") as f:
            if any(k.startswith("traj_") for k in f.keys()):
                episodes = _read_maniskill_trajectories(f, path)
            else:
                arrays = {k: f[k][()] for k in f.keys() if isinstance(f[k], h5py.Dataset)}
                episodes = _split_d4rl(arrays, path)
    except OSError as error:
        raise BenchError(f"cannot read {path}: truncated or not an HDF5 file ({error})") from None
    except KeyError as error:
        raise BenchError(f"{path}: missing dataset {error} in HDF5 file") from None
    return DemoDataset(episodes, {"source": str(path)})


def _read_maniskill_trajectories(f, path: Path) -> list[Episode]:
    seeds = _maniskill_seeds(path)
    keys = sorted((k for k in f.keys() if k.startswith("traj_")), key=lambda k: int(k.split("_")[1]))
    episodes = []
    for key in keys:
        group = f[key]
        obs = group["obs"][()]
        if obs.dtype.names is not None or obs.ndim != 2:
            raise BenchError(f"{path}:{key}: observations are not flat state vectors; replay the "
                             "trajectories with `-o state` first")
        actions = group["actions"][()].astype(np.float32)
        success = group["success"][()].astype(bool) if "success" in group else None
        rewards = group["rewards"][()] if "rewards" in group else np.zeros(len(actions))
        episodes.append(Episode(obs[:-1].astype(np.float32), actions, rewards.astype(np.float32),
                                success, obs[-1].astype(np.float32), seeds.get(key)))
    return episodes


def _maniskill_seeds(path: Path) -> dict[str, int]:
    """ManiSkill keeps each episode's reset seed in a JSON file next to the HDF5."""
    sidecar = path.with_suffix(".json")
    if not sidecar.exists():
        return {}
    seeds = {}
    for ep in json.loads(sidecar.read_text()).get("episodes", []):
        seed = ep.get("reset_kwargs", {}).get("seed", ep.get("episode_seed"))
        if isinstance(seed, list):
            seed = seed[0]
        if seed is not None:
            seeds[f"traj_{ep['episode_id']}"] = int(seed)
    return seeds


def _split_d4rl(arrays: dict[str, np.ndarray], path: Path) -> list[Episode]:
    if "episode_lengths" in arrays:
        lengths = arrays["episode_lengths"].astype(np.int64).reshape(-1)
    elif "terminals" in arrays or "timeouts" in arrays:
        n = len(arrays["actions"])
        ends = np.zeros(n, bool)
        for key in ("terminals", "timeouts"):
            if key in arrays:
                ends |= arrays[key].reshape(-1).astype(bool)
        ends[-1] = True
        cuts = np.flatnonzero(ends) + 1
        lengths = np.diff(np.concatenate([[0], cuts]))
    else:
        raise BenchError(f"{path}: needs episode_lengths or terminals/timeouts to split episodes")
    return split_flat(arrays, lengths, str(path))
