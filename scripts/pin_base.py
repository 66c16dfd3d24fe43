"""Pin a trained base policy into the repository, and render the pinned bases' table.

    python scripts/pin_base.py pin --run-dir $BENCH_DATA/base/adroit/Door/bet/<key> \
        --out results/bases/door --name bet --command "bench train-base ..."
    python scripts/pin_base.py table results/bases      # the README's table, from pin.json files
    python scripts/pin_base.py selection results/bases/pen/bet_evals.csv   # a run's selection evaluations

``pin`` copies the run's selected checkpoint (``best.pt``) to ``OUT/NAME.pt`` and writes
``OUT/NAME.json``: its sha256, the store key, the selection and the 100 fresh episodes' success,
training time, CPU and the exact command. ``table`` renders one row per pinned base from those
files and, where ``OUT/robustness/probe_<label>_<mode>.json`` exists for the pinned checkpoint
(``scripts/base_robustness.py``), its probe row, beside the paper's base success (``tab:bet_modified``).
``selection`` renders a training run's selection evaluations as a table: step, samples seen,
success.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from bench.rundir import atomic_write, write_json  # noqa: E402
from bench.training import cpu_model  # noqa: E402

# the paper's BeT bases (appendix, success of the plain and the modified base)
PAPER = {"adroit/Door": (0.78, 0.77), "adroit/Pen": (0.65, 0.63), "adroit/Hammer": (0.23, 0.21),
         "adroit/Relocate": (0.20, 0.13), "maniskill/StackCube": (0.71, 0.67)}


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def pin(run_dir: Path, out: Path, name: str, command: str, label: str | None) -> dict:
    result = json.loads((run_dir / "result.json").read_text())
    config = json.loads((run_dir / "config.json").read_text())
    out.mkdir(parents=True, exist_ok=True)
    target = out / f"{name}.pt"
    shutil.copyfile(run_dir / "best.pt", target.with_suffix(".tmp"))
    target.with_suffix(".tmp").replace(target)
    best = next(e for e in result["evals"] if e["step"] == result["best_step"])
    record = {"task": config["task"], "arch": config["config"]["arch"], "file": target.name,
              "sha256": sha256(target), "key": run_dir.name, "label": label,
              "rollout_mode": config["config"]["eval"]["rollout_mode"],
              "steps": result["steps"], "batch_size": config["config"]["optim"]["batch_size"],
              "best_step": result["best_step"], "selection_success": best["success_once"],
              "selection_episodes": best["episodes"], "final_success": result["final_success"],
              "final_episodes": result["final_episodes"], "train_time_s": result["train_time"],
              "wall_time_s": result["wall_time"], "cpu": cpu_model(), "command": command,
              "dataset": config.get("dataset", {}).get("path") or config.get("dataset", {}).get("source")}
    write_json(out / f"{name}.json", record)
    return record


def table(root: Path) -> str:
    lines = ["| task | base | training samples seen | success, 100 fresh episodes | paper | clean / N(0, 0.03) / +-alpha (probe) "
             "| mode | sha256 | train time | CPU |", "|---|---|---|---|---|---|---|---|---|---|"]
    for path in sorted(root.glob("*/*.json")):
        r = json.loads(path.read_text())
        if "sha256" not in r:
            continue
        paper = PAPER.get(r["task"], (None, None))[1 if "modified" in r["file"] else 0]
        probe = _probe_cell(path.parent, r)
        samples = r["best_step"] * r["batch_size"] / 1e6  # what the pinned checkpoint saw
        lines.append(f"| {r['task']} | [{r['file']}]({path.parent.name}/{r['file']}) | {samples:.1f}M "
                     f"(step {r['best_step']} of {r['steps']}) | {r['final_success']:.0%} | "
                     f"{'-' if paper is None else f'{paper:.0%}'} | {probe} | {r['rollout_mode']} | "
                     f"`{r['sha256'][:12]}` | {r['train_time_s'] / 3600:.1f} h | {r['cpu']} |")
    return "\n".join(lines) + "\n"


def selection(evals: Path) -> str:
    """Step, training samples seen and selection success of each evaluated checkpoint of a run,
    from its evals.csv (a training run's, or a pinned base's ``NAME_evals.csv``); the batch size
    from the run's config.json beside it, or the pin record ``NAME.json``."""
    import csv

    config, record = evals.parent / "config.json", evals.parent / f"{evals.stem.removesuffix('_evals')}.json"
    if config.exists():
        batch = json.loads(config.read_text())["config"]["optim"]["batch_size"]
    elif record.exists():
        batch = json.loads(record.read_text())["batch_size"]
    else:
        sys.exit(f"pin_base.py: no {config.name} or {record.name} beside {evals} for the batch size")
    rows = list(csv.DictReader(evals.open()))
    success = [float(r["success_once"]) for r in rows]
    best = success.index(max(success))  # the first maximum: the one training selects
    cells = [(f"{int(r['step']):,}", f"{int(r['step']) * batch / 1e6:.1f}M", f"**{v:.0%}**" if i == best else f"{v:.0%}")
             for i, (r, v) in enumerate(zip(rows, success))]
    lines = [["step", *[c[0] for c in cells]], ["samples", *[c[1] for c in cells]],
             [f"selection success ({rows[0]['episodes']} ep.)", *[c[2] for c in cells]]]
    text = [f"| {' | '.join(lines[0])} |", "|" + "---|" * len(lines[0])]
    return "\n".join(text + [f"| {' | '.join(line)} |" for line in lines[1:]]) + "\n"


ALPHA = {"adroit/Door": 0.3, "adroit/Pen": 0.3, "adroit/Hammer": 0.3, "adroit/Relocate": 0.2,
         "maniskill/StackCube": 0.03}  # the paper's residual bound for a BeT base (tab:hp)


def _probe_cell(folder: Path, record: dict) -> str:
    path = folder / "robustness" / f"probe_{record.get('label')}_{record['rollout_mode']}.json"
    if not path.exists():
        return "-"
    rows = json.loads(path.read_text())["rows"]
    alpha = ALPHA.get(record["task"])

    def success(kind: str, size: float) -> str:
        hit = [r["success"] for r in rows if r["perturbation"] == kind and abs(r["size"] - size) < 1e-9]
        return f"{hit[0]:.0%}" if hit else "-"
    return (f"{success('none', 0.0)} / {success('noise', 0.03)} / "
            f"{success('offset', alpha)}, {success('offset', -alpha)} ({rows[0]['episodes']} ep.)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("pin")
    p.add_argument("--run-dir", required=True, type=Path)
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--name", required=True)
    p.add_argument("--command", required=True, dest="train_command", help="the exact train-base command")
    p.add_argument("--label", default=None, help="its label in OUT/robustness (the probe row of the table)")
    t = sub.add_parser("table")
    t.add_argument("root", type=Path)
    e = sub.add_parser("selection")
    e.add_argument("evals", type=Path, help="a run's evals.csv (or a pinned base's NAME_evals.csv)")
    args = parser.parse_args()
    if args.command == "pin":
        print(json.dumps(pin(args.run_dir, args.out, args.name, args.train_command, args.label), indent=2))
    elif args.command == "selection":
        print(selection(args.evals), end="")
    else:
        text = table(args.root)
        atomic_write(args.root / "table.md", text)
        print(text, end="")


if __name__ == "__main__":
    main()
