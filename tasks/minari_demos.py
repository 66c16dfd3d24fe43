"""Load demonstrations from Minari (the D4RL Adroit human demos: ``D4RL/door/human-v2``, ...)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tasks.dataset import DemoDataset, Episode
from tasks.errors import BenchError


def load(dataset_id: str, download: bool = True) -> tuple[DemoDataset, Path]:
    """Read a Minari dataset (local first, then a download); return it and where it lives."""
    import minari
    from minari.storage import get_dataset_path

    try:
        data = minari.load_dataset(dataset_id, download=False)
    except FileNotFoundError:
        if not download:
            raise BenchError(f"Minari dataset {dataset_id!r} is not available locally") from None
        try:
            data = minari.load_dataset(dataset_id, download=True)
        except Exception as error:  # network errors come from several HTTP libraries
            reason = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
            raise BenchError(
                f"could not download Minari dataset {dataset_id!r} ({reason}); without network, run "
                f"`minari download {dataset_id}` elsewhere and copy it under $MINARI_DATASETS_PATH, "
                "or pass a local file with --from PATH") from None
    episodes = []
    for ep in data.iterate_episodes():
        obs = np.asarray(ep.observations, dtype=np.float32)
        if obs.ndim != 2:
            raise BenchError(f"Minari dataset {dataset_id!r} has non-flat observations")
        success = ep.infos.get("success") if isinstance(ep.infos, dict) else None
        episodes.append(Episode(
            observations=obs[:-1], actions=np.asarray(ep.actions, dtype=np.float32),
            rewards=np.asarray(ep.rewards, dtype=np.float32),
            # infos include the reset step: entry t+1 belongs to action t
            success=None if success is None else np.asarray(success, dtype=bool)[1:],
            final_observation=obs[-1], seed=None,
        ))
    if not episodes:
        raise BenchError(f"Minari dataset {dataset_id!r} has no episodes")
    return DemoDataset(episodes, {"source": f"minari:{dataset_id}"}), Path(get_dataset_path(dataset_id))
