"""Runs made with different versions of a package that changes the numbers (torch, mujoco,
mani-skill, gymnasium-robotics): `bench table` and `bench reproduce` say so in one line on stderr."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np

from bench import rundir
from bench.cli import main
from bench.reproduce import installed_versions
from bench.training import train_online
from tests.methods.test_online import DOOR, TINY, tiny_base

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
from synthetic_results import write_run  # noqa: E402

PACKAGES = {"torch": "2.13.0+cpu", "numpy": "1.26.4", "mujoco": "4.2.0", "mani-skill": "3.0.1",
            "gymnasium-robotics": "1.4.2"}


def _sweep(root: Path, mujoco: dict[int, str | None]) -> Path:
    """Two methods x three seeds on Pen; ``mujoco``: seed -> the version its runs record (None:
    a run from before versions were recorded)."""
    steps = np.array([0, 100, 200])
    for method in ("policy_decorator", "residual_rl"):
        for seed, version in mujoco.items():
            run = root / "adroit/Pen" / method / "mlp" / f"seed={seed}"
            write_run(run, "adroit/Pen", method, seed, np.array([0.5, 0.6, 0.7 + 0.05 * seed]), steps)
            if version is not None:
                info = json.loads((run / rundir.INFO).read_text())
                info["provenance"] = {"packages": {**PACKAGES, "mujoco": version}}
                (run / rundir.INFO).write_text(json.dumps(info))
    return root


def _versions_lines(err: str) -> list[str]:
    return [line for line in err.splitlines() if "versions" in line or "was made with" in line]


def test_a_table_of_runs_of_two_mujoco_versions_says_so_in_one_line_and_prints_the_same_table(tmp_path, capsys):
    same = _sweep(tmp_path / "same", {0: "4.2.0", 1: "4.2.0", 2: "4.2.0"})
    mixed = _sweep(tmp_path / "mixed", {0: "4.1.0", 1: "4.2.0", 2: None})
    for fmt in ("markdown", "json", "csv"):
        assert main(["table", str(same), "--format", fmt]) == 0
        quiet = capsys.readouterr()
        assert _versions_lines(quiet.err) == []
        assert main(["table", str(mixed), "--format", fmt]) == 0
        loud = capsys.readouterr()
        assert loud.out == quiet.out  # stdout, JSON and CSV as they were
        assert _versions_lines(loud.err) == [
            f"bench table: {mixed} pools runs made with different mujoco versions (4.1.0: 2 runs, 4.2.0: 2 runs, "
            "unrecorded: 2 runs); compare within one version or rerun"]


def test_runs_that_record_no_versions_or_one_version_are_not_a_mix(tmp_path, capsys):
    old = _sweep(tmp_path / "old", {0: None, 1: None, 2: "4.2.0"})
    assert main(["table", str(old)]) == 0
    assert _versions_lines(capsys.readouterr().err) == []
    done = _sweep(tmp_path / "done", {0: "4.1.0", 1: "4.2.0", 2: "4.2.0"})
    for method in ("policy_decorator", "residual_rl"):  # the 4.1.0 runs unfinished: --done leaves them out
        (done / "adroit/Pen" / method / "mlp/seed=0" / "DONE").unlink()
        info = json.loads((done / "adroit/Pen" / method / "mlp/seed=0" / rundir.INFO).read_text())
        (done / "adroit/Pen" / method / "mlp/seed=0" / rundir.INFO).write_text(json.dumps({**info, "status": "running"}))
    assert main(["table", str(done), "--done"]) == 0
    assert _versions_lines(capsys.readouterr().err) == []
    assert main(["table", str(done)]) == 0
    assert "(4.1.0: 2 runs, 4.2.0: 4 runs)" in capsys.readouterr().err


def test_reproducing_a_run_made_with_another_mujoco_names_both_versions_in_one_line(tmp_path, capsys):
    stored = tmp_path / "stored"
    train_online(DOOR, "policy_decorator", "mlp", steps=600, overrides=[*TINY, "method.H=1000"], out=stored,
                 base_checkpoint=tiny_base(tmp_path), progress=False)
    assert main(["reproduce", str(stored), "--steps", "200"]) in (0, 1)
    assert _versions_lines(capsys.readouterr().err) == []  # made on this machine: nothing to say

    elsewhere = tmp_path / "elsewhere"
    shutil.copytree(stored, elsewhere)
    here = installed_versions()["mujoco"]
    other = "4.1.0" if here != "4.1.0" else "4.2.0"
    info = json.loads((elsewhere / rundir.INFO).read_text())
    info["provenance"]["packages"]["mujoco"] = other
    (elsewhere / rundir.INFO).write_text(json.dumps(info))
    assert main(["reproduce", str(elsewhere), "--steps", "200"]) in (0, 1)
    assert _versions_lines(capsys.readouterr().err) == [
        f"bench reproduce: {elsewhere} was made with mujoco {other}, this machine has mujoco {here}; "
        "the comparison may differ for that alone"]
