"""Engine changes keep the committed study's numbers: the start of a stored Policy Decorator run
(results/pen_comparison), replayed by `bench reproduce --steps` from its own config.json and
base checkpoint, logs exactly the rows the stored run logged. Floats depend on the CPU, so the replay runs only on the CPU
model and torch build that produced the run, and only with the very base it ran on (its
run.json records the checkpoint's sha256; the study's bases are committed beside it, since the
same recipe retrained on another machine gives other weights); elsewhere it says why it is
skipped."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from bench.training import file_sha256

ROOT = Path(__file__).resolve().parents[2]
STUDY = ROOT / "results" / "pen_comparison"
REPLAY_STEPS = 4000  # two training-log rows, the first 2000 with updates


def _stored_run() -> Path | None:
    """The first finished Policy Decorator run of the study that records its base's digest, one
    that also records its CPU's signature first."""
    found = []
    for run_dir in sorted((STUDY / "adroit" / "Pen" / "policy_decorator" / "mlp").glob("seed=*")):
        run = json.loads((run_dir / "run.json").read_text()) if (run_dir / "DONE").exists() else None
        if run and run["base_policy"].get("sha256"):
            found.append(("cpu_signature" not in run["provenance"], run_dir))
    return min(found)[1] if found else None


def _base_checkpoint(recorded: str, digest: str) -> Path | None:
    """Where the stored run's base is on this machine: its recorded path or the study's copy."""
    for path in (Path(recorded), *sorted((STUDY / "bases").glob("*.pt"))):
        if path.exists() and file_sha256(path) == digest:
            return path
    return None


@pytest.mark.slow
def test_the_start_of_a_stored_policy_decorator_run_replays_exactly(tmp_path):
    stored_dir = _stored_run()
    if stored_dir is None:
        pytest.skip(f"no finished stored run under {STUDY} records its base checkpoint's digest")
    run = json.loads((stored_dir / "run.json").read_text())
    provenance = run["provenance"]
    from bench.reproduce import _machine_warnings

    unlike = _machine_warnings(provenance)  # the floats are the stored run's only on its CPU and torch build
    if unlike:
        pytest.skip("; ".join(unlike))
    checkpoint = _base_checkpoint(run["base_policy"]["checkpoint"], run["base_policy"]["sha256"])
    if checkpoint is None:
        pytest.skip(f"the stored run's base (sha256 {run['base_policy']['sha256'][:12]}) is not on this machine")
    done = subprocess.run([sys.executable, "-m", "bench.cli", "reproduce", str(stored_dir), "--steps", str(REPLAY_STEPS),
                           "--base-ckpt", str(checkpoint)], capture_output=True, text=True, cwd=ROOT)
    assert done.returncode == 0, (done.stdout + done.stderr)[-2000:]
    rows = re.search(r"reproduced, (\d+) evaluations and (\d+) training-log rows", done.stdout)
    assert rows and int(rows[1]) == 1 and int(rows[2]) > 10, done.stdout  # the step-0 evaluation; the log's rows
