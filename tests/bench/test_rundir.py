"""The run directory's owner: checked readers, one writer per run, repair and extension."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bench import rundir
from bench.results import load_results, run_table
from bench.tables import summary
from bench.training import train_online
from tasks.errors import BenchError
from tests.methods.test_online import DOOR, TINY, read_csv, tiny_base

HEADER = "env_step,env_steps_actual,decisions,updates,wall_time,policy,success_once,success_at_end,return,length\n"


def fake_run(root: Path, seed: int, rows: list[str], done: bool = True, total: int = 200, every: int = 100) -> Path:
    """A run directory in the layout bench writes (metrics given as CSV lines)."""
    run_dir = rundir.run_path(root, DOOR, "policy_decorator", "mlp", seed)
    rundir.write_json(run_dir / rundir.INFO, {"task": DOOR, "method": "policy_decorator", "seed": seed,
                                              "status": "done" if done else "failed"})
    rundir.write_json(run_dir / rundir.CONFIG, {"config": {"engine": {"total_steps": total, "eval_every": every}}})
    rundir.atomic_write(run_dir / rundir.EVALS, HEADER + "".join(rows))
    if done:
        rundir.atomic_write(run_dir / rundir.DONE, "x\n")
    return run_dir


def row(step: int, success) -> str:
    return f"{step},{step},{step},0,1.0,learned,{success},{success},-5.0,100\n"


GOOD = [row(0, 0.4), row(100, 0.5), row(200, 0.6)]


@pytest.mark.parametrize("damage, reason", [
    (lambda t: t.replace("0.6,0.6", "nan,0.6"), "is not finite"),
    (lambda t: t[:-6], "cut mid-line"),
    (lambda t: t.rsplit("\n", 2)[0] + "\n", "2 evaluations, the config asks for 3"),  # last row gone, DONE kept
    (lambda t: t.replace("success_once,", ""), "missing columns"),
    (lambda t: t + "300,1,2\n", "too few fields"),
])
def test_a_damaged_eval_csv_is_named_and_left_out(tmp_path, damage, reason):
    fake_run(tmp_path, 0, GOOD)
    bad = fake_run(tmp_path, 1, GOOD)
    path = bad / rundir.EVALS
    path.write_text(damage(path.read_text()))
    state = rundir.inspect(bad)
    assert state.status == "damaged" and reason in state.error and str(path) in state.error
    warnings = []
    table = load_results(tmp_path, warn=lambda *a, **k: warnings.append(a[0]))
    assert set(table.seed) == {0} and any(reason in w for w in warnings)
    assert summary(table).iloc[0]["final_mean"] == pytest.approx(0.6)  # the good run's last evaluation, not step 0
    runs = run_table(tmp_path).set_index("seed")
    assert runs.loc[1, "status"] == "damaged" and runs.loc[0, "status"] == "done"


def test_a_run_json_that_is_not_json_is_damaged_not_done(tmp_path):
    bad = fake_run(tmp_path, 0, GOOD)
    (bad / rundir.INFO).write_text('{"task": "adroit/Do')
    runs = run_table(tmp_path)
    assert list(runs.status) == ["damaged"] and "not valid JSON" in runs.error[0]
    assert runs.task[0] == DOOR and runs.seed[0] == 0  # identity from the layout
    out = subprocess.run([sys.executable, "-m", "bench.cli", "status", str(tmp_path)], capture_output=True, text=True)
    assert out.returncode == 0 and "damaged: " in out.stdout and "rerun the sweep" in out.stdout
    fake_run(tmp_path, 2, GOOD)
    started = rundir.run_path(tmp_path, DOOR, "policy_decorator", "mlp", 1)  # no evaluation yet: no last step
    rundir.write_json(started / rundir.INFO, {"task": DOOR, "method": "policy_decorator", "seed": 1,
                                              "status": "failed"})
    out = subprocess.run([sys.executable, "-m", "bench.cli", "status", str(tmp_path), "--json"],
                         capture_output=True, text=True)
    status = json.loads(out.stdout, parse_constant=lambda c: pytest.fail(f"{c} in JSON"))  # NaN is null
    assert status["counts"] == {"damaged": 1, "failed": 1, "done": 1}
    assert [r["last_step"] for r in sorted(status["runs"], key=lambda r: r["seed"])] == [None, None, 200]


def test_writes_are_whole_files(tmp_path):
    path = tmp_path / "a.csv"
    rundir.atomic_write(path, "x\n")
    rundir.atomic_write(path, "y\n")
    assert path.read_text() == "y\n" and [p.name for p in tmp_path.iterdir()] == ["a.csv"]  # no temp left


def test_one_writer_per_run_directory(tmp_path):
    run_dir = tmp_path / "run"
    holder = subprocess.Popen([sys.executable, "-c", (
        "import sys, time; from bench.rundir import RunLock; lock = RunLock(sys.argv[1]).acquire(); "
        "print('held', flush=True); time.sleep(60)"), str(run_dir)], stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"  # an event, not a sleep
    try:
        assert rundir.holder(run_dir)["pid"] == holder.pid and rundir.is_held(run_dir)
        with pytest.raises(BenchError, match=f"pid {holder.pid} on "):
            rundir.RunLock(run_dir).acquire()
    finally:
        holder.kill()  # kill -9: the OS releases the lock
        holder.wait()
    assert rundir.holder(run_dir) is None
    (run_dir / f".run.json.{holder.pid}.tmp").write_text("{")  # a killed writer's unrenamed temp file
    with rundir.RunLock(run_dir):
        assert rundir.is_held(run_dir)
        assert [p.name for p in run_dir.iterdir()] == [rundir.LOCK]  # the next holder removes it
        (run_dir / "eval.csv").write_text("env_step\n")
    assert sorted(p.name for p in run_dir.iterdir()) == sorted([rundir.LOCK, "eval.csv"])  # kept


def test_a_run_that_fails_before_writing_leaves_no_directory(tmp_path):
    run_dir = tmp_path / "run"
    with rundir.RunLock(run_dir):
        assert (run_dir / rundir.LOCK).exists()
    assert not run_dir.exists()
    # the CLI: dropout asked of an MLP base fails after the lock was taken
    out = subprocess.run([sys.executable, "-m", "bench.cli", "train", DOOR, "--method", "policy_decorator",
                          "--base", "mlp", "--base-ckpt", str(tiny_base(tmp_path)), "--set", "base_rollout=dropout",
                          "--out", str(run_dir)], capture_output=True, text=True)
    assert out.returncode == 2 and "dropout" in out.stderr and "Traceback" not in out.stderr
    assert not run_dir.exists()


def _train(tmp_path, out, steps=1200, **kwargs):
    ckpt = tiny_base(tmp_path)
    return train_online(DOOR, "policy_decorator", "mlp", steps=steps, overrides=[*TINY, "method.H=1000"], out=out,
                        base_checkpoint=ckpt, progress=False, **kwargs)


def _metrics(run_dir):
    evals = [{k: v for k, v in r.items() if k != "wall_time"} for r in read_csv(run_dir / rundir.EVALS)]
    train = [{k: v for k, v in r.items() if k != "wall_time"} for r in read_csv(run_dir / rundir.TRAIN)
             if not (r["key"] == "sps" or r["key"].endswith("_seconds"))]
    return evals, train


def test_a_second_train_on_a_held_run_is_refused_in_one_line(tmp_path):
    run_dir = tmp_path / "run"
    lock = rundir.RunLock(run_dir).acquire()
    try:
        out = subprocess.run([sys.executable, "-m", "bench.cli", "train", DOOR, "--method", "policy_decorator",
                              "--out", str(run_dir)], capture_output=True, text=True)
    finally:
        lock.release()
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1
    assert f"pid {os.getpid()}" in out.stderr and not (run_dir / rundir.INFO).exists()


@pytest.mark.slow
def test_damaged_done_run_is_repaired_and_a_done_run_is_extended_exactly(tmp_path):
    run = tmp_path / "run"
    _train(tmp_path, run)
    before = _metrics(run)
    again = _train(tmp_path, run)
    assert again["skipped"] is True
    (run / rundir.EVALS).write_text((run / rundir.EVALS).read_text()[:-9])  # torn last row
    assert rundir.inspect(run).status == "damaged"
    repaired = _train(tmp_path, run)
    assert repaired["status"] == "done" and not repaired.get("skipped")
    assert _metrics(run) == before and rundir.inspect(run).status == "done"
    info = json.loads((run / rundir.INFO).read_text())
    assert "cut mid-line" in info["repairs"][0]["problems"][0]
    # more steps on a done run: continued from its last checkpoint, as if asked for from the start
    _train(tmp_path, run, steps=2400)
    whole = tmp_path / "whole"
    _train(tmp_path, whole, steps=2400)
    assert _metrics(run) == _metrics(whole)
    assert [int(r["env_step"]) for r in read_csv(run / rundir.EVALS)] == [0, 600, 1200, 1800, 2400]
    info = json.loads((run / rundir.INFO).read_text())
    assert info["extensions"][0]["from"] == 1200 and info["extensions"][0]["to"] == 2400
    assert rundir.inspect(run).status == "done"
    # a run written before a field existed (here: a method option) is still the same run
    stored = json.loads((run / rundir.CONFIG).read_text())
    del stored["config"]["method"]["alpha_from_demos"], stored["config"]["sac"]["entropy_backup"]
    (run / rundir.CONFIG).write_text(json.dumps(stored))
    assert _train(tmp_path, run, steps=2400)["skipped"] is True
    with pytest.raises(BenchError, match=r"different config \(sac.batch_size\)"):
        train_online(DOOR, "policy_decorator", "mlp", steps=2400, overrides=[*TINY, "method.H=1000",
                     "sac.batch_size=32"], out=run, base_checkpoint=tiny_base(tmp_path), progress=False)


def test_a_read_only_out_is_one_line(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        if os.access(ro, os.W_OK):  # root ignores permissions; use a path under a file instead
            target = tmp_path / "file"
            target.write_text("")
            out_dir = target / "run"
        else:
            out_dir = ro / "run"
        start = time.time()
        out = subprocess.run([sys.executable, "-m", "bench.cli", "train", DOOR, "--method", "base", "--base", "mlp",
                              "--out", str(out_dir)], capture_output=True, text=True)
    finally:
        ro.chmod(0o700)
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1, out.stderr
    assert "cannot create" in out.stderr or "cannot write" in out.stderr
    assert time.time() - start < 60


def test_sweeps_started_side_by_side_into_one_out_keep_each_others_runs(tmp_path, monkeypatch):
    import threading

    real_read = rundir.read_sweep

    def slow_read(out):  # widens the read-merge-write window, where an unlocked merge loses runs
        manifest = real_read(out)
        time.sleep(0.2)
        return manifest

    monkeypatch.setattr(rundir, "read_sweep", slow_read)
    runs = [{"task": "adroit/Pen", "method": m, "variant": "mlp", "seed": 0, "args": []} for m in ("a", "b", "c")]
    threads = [threading.Thread(target=rundir.write_sweep, args=(tmp_path, [m["method"]], [], [m])) for m in runs]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert sorted(r["method"] for r in real_read(tmp_path)["runs"]) == ["a", "b", "c"]


def test_a_run_asked_for_again_keeps_its_place_in_sweep_json(tmp_path):
    def run(method, seed, args=()):
        return {"task": "adroit/Pen", "method": method, "variant": "mlp", "seed": seed, "args": list(args)}

    rundir.write_sweep(tmp_path, ["first"], [], [run("a", 0), run("b", 0), run("a", 1)])
    rundir.write_sweep(tmp_path, ["second"], [], [run("b", 0, ["--steps", "2"]), run("b", 1)])
    manifest = rundir.read_sweep(tmp_path)
    assert [(r["method"], r["seed"]) for r in manifest["runs"]] == [("a", 0), ("b", 0), ("a", 1), ("b", 1)]
    assert manifest["runs"][1]["args"] == ["--steps", "2"] and manifest["argv"] == ["second"]
