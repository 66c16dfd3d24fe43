"""I/O errors at a write: one line, exit 1, the previous file intact, a resumable run (a real
300 KB tmpfs where the machine lets root mount one; the unit case everywhere)."""

from __future__ import annotations

import errno
import os
import shutil
import subprocess
import sys

import pytest

from bench import rundir


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path, monkeypatch):
    target = tmp_path / "eval.csv"
    rundir.atomic_write(target, "old\n")

    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(rundir.os, "fsync", full)
    with pytest.raises(rundir.WriteFailed, match=r"cannot write .*eval.csv: No space left on device \(.* KB free"):
        rundir.atomic_write(target, "new\n")
    assert target.read_text() == "old\n" and [p.name for p in tmp_path.iterdir()] == ["eval.csv"]


@pytest.fixture
def tiny_disk(tmp_path):
    mount = tmp_path / "disk"
    mount.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=300k", "tmpfs", str(mount)],
                                           capture_output=True).returncode != 0:
        pytest.skip("cannot mount a small tmpfs here (needs root)")
    yield mount
    subprocess.run(["umount", str(mount)], capture_output=True)


@pytest.mark.slow
def test_a_run_on_a_full_disk_says_so_in_one_line_and_resumes_once_space_is_freed(tiny_disk, tmp_path):
    from tests.methods.test_online import TINY, tiny_base

    ckpt = tiny_base(tmp_path, "adroit/Door", "mlp")
    out = tiny_disk / "run"
    sets = [arg for item in [*TINY, "engine.checkpoint_every=100", "engine.log_every=100"] for arg in ("--set", item)]
    command = [sys.executable, "-m", "bench.cli", "train", "adroit/Door", "--method", "policy_decorator", "--base",
               "mlp", "--base-ckpt", str(ckpt), "--steps", "1200", "--out", str(out), *sets]
    done = subprocess.run(command, capture_output=True, text=True)
    assert done.returncode == 1, done.stderr[-1500:]
    errors = [line for line in done.stderr.splitlines() if line.startswith("bench: error:")]
    assert len(errors) == 1 and "No space left on device" in errors[0] and "KB free" in errors[0]
    assert "Traceback" not in done.stderr
    assert not (out / "DONE").exists()
    # free space: move the run to a roomy disk and finish it there
    roomy = tmp_path / "roomy"
    shutil.copytree(out, roomy, ignore=shutil.ignore_patterns(".*.tmp"))
    again = subprocess.run([*command[:command.index("--out") + 1], str(roomy), *sets], capture_output=True, text=True)
    assert again.returncode == 0, again.stderr[-1500:]
    assert (roomy / "DONE").exists()


def test_a_code_snapshot_that_cannot_be_written_is_one_line_and_leaves_no_half_copy(tmp_path, monkeypatch):
    from bench import executors

    def full(src, dst, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(shutil, "copy2", full)
    with pytest.raises(rundir.WriteFailed, match=r"cannot write .*\.submitit/code/\w+: No space left on device"):
        executors.snapshot_code(tmp_path)
    assert list((tmp_path / ".submitit" / "code").iterdir()) == []  # the staging copy is gone
    monkeypatch.undo()
    snapshot = executors.snapshot_code(tmp_path)  # once space is back it is made whole
    assert (snapshot / "bench" / "executors.py").is_file()
