"""Load demonstrations from Minari (the D4RL Adroit human demos: ``D4RL/door/human-v2``, ...)."""

from __future__ import annotations

import os
import socket
import urllib.parse
import urllib.request
from pathlib import Path

import numpy as np

from tasks.dataset import DemoDataset, Episode
from tasks.errors import BenchError, EnvironmentProblem

PROBE_TIMEOUT_S = 3.0


def load(dataset_id: str, download: bool = True, file_hint: str = "--from PATH") -> tuple[DemoDataset, Path]:
    """Read a Minari dataset (local first, then a download); return it and where it lives.

    ``file_hint`` is how the command in use takes a local file, for the error messages.
    """
    import minari
    from minari.storage import get_dataset_path

    try:
        data = minari.load_dataset(dataset_id, download=False)
    except FileNotFoundError:
        if not download:
            raise BenchError(f"Minari dataset {dataset_id!r} is not available locally") from None
        offline = (f"without network, run `minari download {dataset_id}` elsewhere and copy it under "
                   f"$MINARI_DATASETS_PATH, or pass a local file with {file_hint}")
        # The download client retries for ~25 s, a line each time; one connection attempt says
        # at once whether there is a network to retry on.
        unreachable = _unreachable(_remote_host(dataset_id))
        if unreachable:
            raise EnvironmentProblem(f"could not download Minari dataset {dataset_id!r} "
                                     f"(no network: {unreachable}); {offline}") from None
        try:
            data = minari.load_dataset(dataset_id, download=True)
        except Exception as error:  # network errors come from several HTTP libraries
            reason = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
            raise BenchError(f"could not download Minari dataset {dataset_id!r} ({reason}); {offline}") from None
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


def _remote_host(dataset_id: str) -> tuple[str, int] | None:
    """The (host, port) Minari's client downloads ``dataset_id`` from; None if unknown."""
    remote = dataset_id if "://" in dataset_id else os.environ.get("MINARI_REMOTE", "hf://farama-minari")
    kind = remote.split("://", 1)[0]
    if kind == "hf":
        from huggingface_hub import constants  # its endpoint honours HF_ENDPOINT

        url = urllib.parse.urlsplit(constants.ENDPOINT)
    elif kind == "gcp":
        url = urllib.parse.urlsplit("https://storage.googleapis.com")
    else:
        return None
    if not url.hostname:
        return None
    # Through a proxy, the proxy is what must answer.
    proxy = urllib.request.getproxies().get(url.scheme)
    if proxy and not urllib.request.proxy_bypass(url.hostname):
        proxy_url = urllib.parse.urlsplit(proxy if "://" in proxy else f"http://{proxy}")
        if proxy_url.hostname:
            return proxy_url.hostname, proxy_url.port or 80
    return url.hostname, url.port or (443 if url.scheme == "https" else 80)


def _unreachable(address: tuple[str, int] | None) -> str | None:
    """Why a TCP connection to ``address`` cannot be opened, or None if it can (or is unknown)."""
    if address is None:
        return None
    try:
        socket.create_connection(address, timeout=PROBE_TIMEOUT_S).close()
    except OSError as error:
        return f"cannot reach {address[0]}:{address[1]}: {error.strerror or error}"
    return None
