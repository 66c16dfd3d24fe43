"""``bench quickstart``: the Pen job end to end at toy sizes (real simulator, real training)."""

import re
import subprocess
import sys

from bench import quickstart
from bench.cli import main
from tests.conftest import write_flat_npz

TOY_BASE = ["optim.steps=20", "eval.every=10", "eval.episodes=2", "eval.final_episodes=2", "eval.envs=2"]
TOY_ONLINE = ["sac.learning_starts=100", "sac.batch_size=32", "sac.hidden=[32,32]", "engine.eval_every=200",
              "engine.eval_episodes=2", "engine.eval_envs=2", "engine.checkpoint_every=200", "engine.log_every=100"]


def test_quickstart_trains_a_base_refines_it_and_reports_the_gain(tmp_path, monkeypatch, capsys):
    demos = tmp_path / "pen.npz"
    write_flat_npz(demos, obs_dim=45, act_dim=24, lengths=[20] * 27)  # it keeps the first 25
    monkeypatch.setattr(quickstart, "BASE_OVERRIDES", TOY_BASE)
    monkeypatch.setattr(quickstart, "ONLINE_OVERRIDES", quickstart.ONLINE_OVERRIDES + TOY_ONLINE)
    argv = ["quickstart", "--demos", str(demos), "--steps", "400", "--seeds", "1", "--out", str(tmp_path / "qs")]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "== tasks ==" in out and "adroit/Pen" in out
    assert re.search(r"checkpoint at step (10|20): \d+% selection success", out)
    rows = [line for line in out.splitlines() if line.startswith("| adroit/Pen |")]
    assert [row.split("|")[2].strip() for row in rows] == ["base", "policy_decorator"]
    gain = re.search(r"Policy Decorator: base (\d\.\d\d) -> (\d\.\d\d) after 400 env steps \(([+-]\d+) points, "
                     r"mean of 1 seed\(s\)\)", out)
    assert gain and int(gain[3]) == round(100 * (float(gain[2]) - float(gain[1])))
    run = tmp_path / "qs" / "adroit" / "Pen" / "policy_decorator" / "mlp" / "seed=0"
    config = (run / "config.json").read_text()
    assert '"critic_layer_norm": true' in config and '"H": 20000' in config and '"total_steps": 400' in config
    assert len((run / "eval.csv").read_text().splitlines()) == 1 + 3  # header, steps 0, 200, 400

    # A second call reuses the stored base and the finished runs, and prints the same table.
    assert main(argv) == 0
    again = capsys.readouterr().out
    assert ", stored)" in again and [line for line in again.splitlines() if line.startswith("| adroit/Pen |")] == rows


def test_quickstart_bad_sizes_are_one_line_exit_2():
    out = subprocess.run([sys.executable, "-m", "bench.cli", "quickstart", "--seeds", "0"], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 2 and out.stderr.count("\n") == 1 and "--seeds" in out.stderr
