"""The "writing a method" page's own example plugin (docs/writing-a-method.md, "A complete
example"), taken from the page as a reader would copy it and run in a short real ``bench train``
on adroit/Door: if the page's code breaks, this test fails."""

from __future__ import annotations

import csv
import json
import subprocess
from pathlib import Path

from tests.methods.test_online import DOOR, TINY, _bench, tiny_base

PAGE = Path(__file__).parents[2] / "docs" / "writing-a-method.md"
SECTION = "## A complete example: a clipped residual"


def page_example() -> tuple[str, str]:
    """(the section's python code block, the section's text), as the page holds them."""
    page = PAGE.read_text()
    assert SECTION in page, f"{PAGE} lost its section {SECTION!r}"
    section = page[page.index(SECTION):]
    section = section[:section.index("\n## ", len(SECTION))]
    start = section.index("```python\n") + len("```python\n")
    return section[start:section.index("```", start)], section


def test_the_writing_a_method_page_example_runs_and_records_its_option(tmp_path):
    code, section = page_example()
    plugin = tmp_path / "clipped_residual.py"
    plugin.write_text(code)
    # the page's own commands name this file and method
    assert "bench train adroit/Door --method clipped_residual --plugin clipped_residual.py" in section

    listed = subprocess.run(_bench("config", DOOR, "--method", "clipped_residual", "--plugin", str(plugin), "--json"),
                            capture_output=True, text=True)
    assert listed.returncode == 0, listed.stderr
    keys = {k["key"]: k for k in json.loads(listed.stdout)["keys"]}
    assert keys["method.scale"]["default"] == 0.2 and "bound of the residual" in keys["method.scale"]["help"]

    bad = subprocess.run(_bench("train", DOOR, "--method", "clipped_residual", "--plugin", str(plugin),
                                "--set", "method.scale=3", "--out", str(tmp_path / "bad")),
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "scale must be in (0, 2]" in bad.stderr, bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1 and not (tmp_path / "bad").exists()

    run = tmp_path / "run"
    out = subprocess.run(_bench("train", DOOR, "--method", "clipped_residual", "--plugin", str(plugin),
                                "--base", "mlp", "--base-ckpt", str(tiny_base(tmp_path)), "--steps", "600",
                                "--set", "method.scale=0.3", *[x for o in TINY for x in ("--set", o)],
                                "--out", str(run), "--json"), capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    info = json.loads((run / "run.json").read_text())
    assert info["status"] == "done" and (run / "DONE").exists()
    assert info["method"] == "clipped_residual"
    assert info["method_resolved"] == {"scale": 0.3}  # its option, as resolved() records it
    assert info["plugins"][0]["path"] == str(plugin.resolve()) and "clipped_residual" in info["plugins"][0]["methods"]
    with open(run / "eval.csv") as f:
        evals = list(csv.DictReader(f))
    assert [int(r["env_step"]) for r in evals] == [0, 600]  # the step-0 base and the trained residual
    with open(run / "train.csv") as f:
        rows = list(csv.DictReader(f))
    clipped = [float(r["value"]) for r in rows if r["key"] == "clipped_fraction"]
    assert clipped and all(0 <= v <= 1 for v in clipped)  # its train_metrics() reached train.csv
