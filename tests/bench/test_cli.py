"""The command line: JSON outputs, one-line errors with exit code 2, no prompts."""

import json
import subprocess
import sys

import pytest

from bench.cli import main
from tests.conftest import write_flat_npz


def run_cli(*args, stdin=subprocess.DEVNULL):
    return subprocess.run([sys.executable, "-m", "bench.cli", *args], capture_output=True, text=True,
                          stdin=stdin, timeout=300)


def test_list_tasks_json():
    out = run_cli("list", "tasks", "--json")
    assert out.returncode == 0, out.stderr
    rows = {r["id"]: r for r in json.loads(out.stdout)["tasks"]}
    paper = ["maniskill/StackCube", "maniskill/PegInsertionSide", "maniskill/TurnFaucet",
             "maniskill/PushChair", "adroit/Door", "adroit/Pen", "adroit/Hammer", "adroit/Relocate"]
    assert set(paper) <= set(rows)
    for task_id in ["maniskill/StackCube", "maniskill/PegInsertionSide", "adroit/Door", "adroit/Pen",
                    "adroit/Hammer", "adroit/Relocate"]:
        assert rows[task_id]["available"], rows[task_id]["reason"]
    assert not rows["maniskill/PushChair"]["available"] and rows["maniskill/PushChair"]["reason"]
    assert rows["adroit/Door"]["horizon"] == 300 and rows["maniskill/StackCube"]["act_dim"] == 4


def test_list_tasks_table(capsys):
    assert main(["list", "tasks"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split()[:3] == ["id", "suite", "obs"]
    assert any(line.startswith("maniskill/PushChair") and " no " in line for line in lines)


def test_unknown_task_is_one_line_exit_2():
    out = run_cli("demos", "maniskill/Stackcube", "--num", "1")
    assert out.returncode == 2
    assert out.stderr.count("\n") == 1 and "maniskill/StackCube" in out.stderr
    assert "Traceback" not in out.stderr


def test_bad_arguments_are_one_line_exit_2():
    out = run_cli("demos", "adroit/Door", "--num", "many")
    assert out.returncode == 2 and out.stderr.count("\n") == 1 and "invalid int" in out.stderr
    out = run_cli("list", "methodz")
    assert out.returncode == 2 and out.stderr.count("\n") == 1
    out = run_cli("run", "--methods", "sac", "--tasks", "adroit/Door", "--seeds", "9-5")
    assert out.returncode == 2 and out.stderr.count("\n") == 1 and "runs backwards" in out.stderr


def test_missing_assets_do_not_prompt():
    from tasks.registry import get_task

    if get_task("maniskill/TurnFaucet").availability()[0]:
        pytest.skip("faucet assets are installed here")
    out = run_cli("demos", "maniskill/TurnFaucet", "--num", "1")
    assert out.returncode == 2 and "Traceback" not in out.stderr


def test_demos_from_file_json(tmp_path):
    write_flat_npz(tmp_path / "door.npz", 39, 28, [6, 4])
    out = run_cli("demos", "adroit/Door", "--from", str(tmp_path / "door.npz"), "--json")
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    assert (summary["episodes"], summary["steps"], summary["path"]) == (2, 10, str(tmp_path / "door.npz"))
    assert summary["success_rate"] is None


def test_demos_mismatched_file_exit_2(tmp_path):
    write_flat_npz(tmp_path / "door.npz", 39, 28, [6])
    out = run_cli("demos", "adroit/Pen", "--from", str(tmp_path / "door.npz"))
    assert out.returncode == 2 and out.stderr.count("\n") == 1 and "does not match" in out.stderr


def test_generated_demos_json(stackcube_demos, capsys):
    assert main(["demos", "maniskill/StackCube", "--num", "3", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["cached"] and summary["episodes"] == 3 and summary["success_rate"] == 1.0
    assert summary["path"] == str(stackcube_demos.path)


@pytest.mark.parametrize("content", [b"garbage", None])
def test_a_file_that_is_not_a_checkpoint_is_one_line_of_ours(tmp_path, capsys, content):
    import torch

    path = tmp_path / "corrupt.pt"
    if content is None:
        torch.save({"x": 1}, path)  # a torch file, not a bench checkpoint
    else:
        path.write_bytes(content)
    assert main(["probe-base", "adroit/Door", "--ckpt", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("bench: error: cannot read base-policy checkpoint")
    assert "not a checkpoint bench wrote" in err[0] and "file an issue" not in err[0]


def test_a_threshold_outside_0_1_is_refused(tmp_path, capsys):
    assert main(["table", str(tmp_path), "--threshold", "7"]) == 2
    assert "--threshold is a success rate in (0, 1], got 7.0" in capsys.readouterr().err


PLUGIN = ("from methods.method import register_method\n"
          "from methods.plugins.sac import SAC\n"
          "@register_method\n"
          "class Mine(SAC):\n"
          "    name = 'test_mine'\n"
          "    ablations = {'test_family': [('lr=1', ('sac.actor_lr=1e-3',))]}\n")


def test_run_help_lists_the_ablation_families_a_plugin_file_declares(tmp_path):
    plugin = tmp_path / "mine.py"
    plugin.write_text(PLUGIN)
    plain = run_cli("run", "--help")
    assert plain.returncode == 0 and "policy_decorator" in plain.stdout and "test_family" not in plain.stdout
    with_plugin = run_cli("run", "--help", "--plugin", str(plugin))
    assert with_plugin.returncode == 0, with_plugin.stderr
    assert "test_family (test_mine)" in " ".join(with_plugin.stdout.split())  # help wraps its lines
    missing = run_cli("run", "--help", "--plugin", str(tmp_path / "gone.py"))
    assert missing.returncode == 2 and missing.stderr.count("\n") == 1 and "plugin file not found" in missing.stderr


def test_a_dry_run_prints_the_sweeps_runs_and_what_is_done_and_trains_nothing(tmp_path):
    from bench.training import train_online
    from tests.methods.test_online import TINY

    out = tmp_path / "sweep"
    sweep = ["run", "--methods", "sac", "--tasks", "adroit/Door", "--seeds", "2", "--steps", "200",
             *[x for o in TINY for x in ("--set", o)], "--out", str(out), "--dry-run"]
    first = run_cli(*sweep)
    assert first.returncode == 0, first.stderr
    assert not out.exists()  # nothing written: no sweep.json, no run directory
    lines = first.stdout.splitlines()
    assert lines[0].split() == ["task", "method", "variant", "seed", "state", "run", "directory"]
    assert [line.split()[:5] for line in lines[1:3]] == [["adroit/Door", "sac", "nobase", str(s), "new"] for s in (0, 1)]
    assert lines[1].split()[-1] == str(out / "adroit/Door/sac/nobase/seed=0")
    assert lines[-1].startswith("dry run: 2 runs, 0 done already, 2 to run")
    train_online("adroit/Door", "sac", seed=0, steps=200, overrides=TINY, out=out / "adroit/Door/sac/nobase/seed=0",
                 progress=False)
    again = run_cli(*sweep, "--json")
    assert again.returncode == 0, again.stderr
    rows = json.loads(again.stdout)["runs"]
    assert [(r["seed"], r["state"]) for r in rows] == [(0, "done"), (1, "new")]
    longer = run_cli(*[a if a != "200" else "400" for a in sweep])
    assert "done, extends 200 -> 400 env steps" in longer.stdout and not (out / "sweep.json").exists()


def test_a_done_run_whose_plugin_file_changed_says_so_in_one_line(tmp_path):
    from tests.methods.test_online import TINY

    plugin = tmp_path / "mine.py"
    plugin.write_text(PLUGIN)
    train = ["train", "adroit/Door", "--method", "test_mine", "--plugin", str(plugin), "--steps", "200",
             *[x for o in TINY for x in ("--set", o)], "--out", str(tmp_path / "run")]
    made = run_cli(*train)
    assert made.returncode == 0, made.stderr
    same = run_cli(*train)
    assert same.returncode == 0 and "(already done)" in same.stdout and "changed" not in same.stderr
    plugin.write_text(PLUGIN + "    description = 'edited'\n")
    edited = run_cli(*train)
    assert edited.returncode == 0 and "(already done)" in edited.stdout
    notes = [line for line in edited.stderr.splitlines() if "changed since the run was made" in line]
    assert len(notes) == 1 and "--force" in notes[0] and "another --out" in notes[0] and str(plugin) in notes[0]
    forced = run_cli(*train, "--force")
    assert forced.returncode == 0 and "already done" not in forced.stdout
    assert "changed" not in run_cli(*train).stderr  # redone with the edited file: nothing to say
