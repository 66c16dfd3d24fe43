"""Robustness of base policies as a function of their training budget: a table and a figure.

For each checkpoint (a label, usually its training samples, and a path) this probes the base in
every rollout mode (``bench probe-base``: clean, under N(0, s) noise and under constant +-s
offsets on every action dim) and evaluates it on 100 fresh episodes, then writes
``table.md`` and ``robustness.png`` into ``--out``. Each measurement is one JSON file there,
written when complete and skipped when present, so a killed run goes on where it stopped and
the table and figure regenerate from the committed files alone (``--render-only``).

    python scripts/base_robustness.py --task adroit/Door --out results/bases/door/robustness \
        --ckpt 0.26M=PATH --ckpt 1.0M=PATH --ckpt 3.1M=PATH --ckpt 10.2M=PATH
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

import torch  # noqa: E402

from bench.probe import probe_base  # noqa: E402
from bench.rundir import atomic_write, write_json  # noqa: E402
from bench.training import cpu_model  # noqa: E402

NOISE = (0.01, 0.03, 0.1)
OFFSETS = (0.01, 0.03, 0.1, 0.2, 0.3)
MODES = ("eval", "dropout")


def measure(task: str, label: str, checkpoint: str, out: Path, episodes: int, fresh_episodes: int,
            modes: tuple[str, ...] = MODES) -> None:
    """The probe in each mode and the fresh-episode evaluation of one checkpoint (by the call whose
    modes include the checkpoint's own), each file once."""
    payload = torch.load(checkpoint, weights_only=True, map_location="cpu")
    selection = payload.get("extra", {})
    for mode in modes:
        path = out / f"probe_{label}_{mode}.json"
        if not path.exists():
            rows = probe_base(task, None, checkpoint, NOISE, OFFSETS, episodes=episodes, seed=0,
                              rollout_mode=mode, progress=True)
            write_json(path, {"task": task, "label": label, "checkpoint": str(checkpoint), "mode": mode,
                              "cpu": cpu_model(), "threads": torch.get_num_threads(), "rows": rows})
    path = out / f"fresh_{label}.json"
    mode = payload.get("rollout_mode", "eval")
    if mode in modes and not path.exists():  # seed 1: the seeds training's final evaluation uses, none of the selection's
        rows = probe_base(task, None, checkpoint, (), (), episodes=fresh_episodes, seed=1, rollout_mode=mode)
        write_json(path, {"task": task, "label": label, "checkpoint": str(checkpoint), "mode": mode,
                          "step": selection.get("step"), "selection_success": selection.get("success_once"),
                          "selection_episodes": selection.get("episodes"), "fresh_success": rows[0]["success"],
                          "fresh_episodes": rows[0]["episodes"], "cpu": cpu_model()})


def load(out: Path, labels: list[str]) -> dict:
    data = {}
    for label in labels:
        fresh = json.loads((out / f"fresh_{label}.json").read_text())
        probes = {m: json.loads((out / f"probe_{label}_{m}.json").read_text()) for m in MODES}
        data[label] = {"fresh": fresh, "probes": probes}
    return data


def _cell(rows: list[dict], kind: str, size: float) -> float:
    return next(r["success"] for r in rows if r["perturbation"] == kind and abs(r["size"] - size) < 1e-9)


def table(data: dict) -> str:
    lines = []
    head = ["budget", "step", "selection", "100 fresh"]
    lines.append("| " + " | ".join(head) + " |")
    lines.append("|" + "---|" * len(head))
    for label, d in data.items():
        f = d["fresh"]
        lines.append(f"| {label} | {f['step']} | {f['selection_success']:.0%} ({f['selection_episodes']}) "
                     f"| {f['fresh_success']:.0%} ({f['mode']}) |")
    for mode in MODES:
        cols = ["clean"] + [f"N(0, {s:g})" for s in NOISE] + [f"{sign}{s:g}" for s in OFFSETS for sign in "+-"]
        episodes = next(iter(data.values()))["probes"][mode]["rows"][0]["episodes"]
        lines += ["", f"Probe, `{mode}` rollout mode ({episodes} fixed-seed episodes per condition):", "",
                  "| budget | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
        for label, d in data.items():
            rows = d["probes"][mode]["rows"]
            cells = [_cell(rows, "none", 0.0)] + [_cell(rows, "noise", s) for s in NOISE]
            cells += [_cell(rows, "offset", sign * s) for s in OFFSETS for sign in (1, -1)]
            lines.append(f"| {label} | " + " | ".join(f"{c:.0%}" for c in cells) + " |")
    return "\n".join(lines) + "\n"


def figure(data: dict, path: Path, task: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(10, 7), sharey=True)
    for row, mode in enumerate(MODES):
        for label, d in data.items():
            rows = d["probes"][mode]["rows"]
            clean = _cell(rows, "none", 0.0)
            axes[row, 0].plot([0, *NOISE], [clean] + [_cell(rows, "noise", s) for s in NOISE], "o-", label=label)
            signed = sorted({r["size"] for r in rows if r["perturbation"] == "offset"} | {0.0})
            axes[row, 1].plot(signed, [clean if s == 0 else _cell(rows, "offset", s) for s in signed], "o-", label=label)
        axes[row, 0].set_xscale("symlog", linthresh=0.01)
        axes[row, 1].set_xscale("symlog", linthresh=0.01)
        axes[row, 0].set_title(f"{mode} mode: N(0, s) on every action dim")
        axes[row, 1].set_title(f"{mode} mode: constant offset on every action dim")
        axes[row, 0].set_ylabel("success")
    for ax in axes[1]:
        ax.set_xlabel("s (env action units)")
    axes[0, 0].legend(title="training samples")
    fig.suptitle(f"{task}: BeT robustness by training budget (batch 2048, lr 1e-4)")
    fig.tight_layout()
    fig.savefig(path.with_suffix(".tmp.png"), dpi=110)
    plt.close(fig)
    path.with_suffix(".tmp.png").replace(path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", required=True)
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--ckpt", action="append", default=[], metavar="LABEL=PATH")
    parser.add_argument("--labels", default=None, help="with --render-only: the labels in order, comma-separated")
    parser.add_argument("--episodes", type=int, default=50, help="episodes per probe condition")
    parser.add_argument("--fresh-episodes", type=int, default=100)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--render-only", action="store_true", help="only the table and figure, from the JSON files")
    parser.add_argument("--modes", default=",".join(MODES),
                        help="measure only these rollout modes (the fresh episodes with the checkpoint's own): "
                             "two processes, one per mode, use two cores")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    pairs = [item.split("=", 1) for item in args.ckpt]
    if any(len(p) != 2 for p in pairs):
        sys.exit("base_robustness.py: --ckpt expects LABEL=PATH")
    labels = [p[0] for p in pairs] if pairs else (args.labels or "").split(",")
    args.out.mkdir(parents=True, exist_ok=True)
    if not args.render_only:
        modes = tuple(m for m in args.modes.split(",") if m)
        if not set(modes) <= set(MODES):
            sys.exit(f"base_robustness.py: --modes takes {', '.join(MODES)}")
        for label, path in pairs:
            measure(args.task, label, path, args.out, args.episodes, args.fresh_episodes, modes)
    data = load(args.out, [label for label in labels if label])
    atomic_write(args.out / "table.md", table(data))
    figure(data, args.out / "robustness.png", args.task)
    print(table(data), end="")


if __name__ == "__main__":
    main()
