"""Refresh a study README's tables from its done runs, for studies that grow across sessions.

    python scripts/refresh_study_tables.py results/pen_comparison [--runs-table] [--smoothness 50] [--last 3]

Each markdown table in DIR/README.md is replaced by the output of the `bench table DIR --done`
variant (plain, --intervals, --curves, --timing) whose columns include all of the README
table's columns, projected onto them (a README may leave out columns such as task or variant);
tables that match none stay as they are. ``--runs-table`` also rewrites the table whose header
starts with ``| group | runs |``: per method and variant, the commit each run.json records and
which base weights it ran (B2: a checkpoint in DIR/bases/, by its recorded sha256; B1: the
earlier weights, from before run.json recorded the digest), and each seed's success at its first
and last evaluation. ``--smoothness N`` also refreshes the table of `bench smoothness DIR
--episodes N` (which rolls out the done runs not yet recorded whose checkpoints are on this
machine, and reports every run's record). ``--last K`` adds the summary and ranking by each run's mean of
its last K evaluations (the protocol's metric; their headers say so, so both kinds can stand in
one README). A fenced block right after a line naming ``scripts/study_seeds.py DIR`` (with no
other option) gets that script's per-seed lines.
"""

from __future__ import annotations

import argparse
import hashlib
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

from bench import rundir
from bench.results import scan_runs

VARIANTS = ([], ["--intervals"], ["--curves"], ["--timing"])


def columns(header: str) -> list[str]:
    return [c.strip() for c in header.strip().strip("|").split("|")]


def tables(lines: list[str]) -> list[tuple[int, int]]:
    """(first, end) line ranges of the markdown tables in ``lines``."""
    found, i = [], 0
    while i < len(lines):
        if lines[i].startswith("|") and i + 1 < len(lines) and lines[i + 1].startswith("|---"):
            end = i + 2
            while end < len(lines) and lines[end].startswith("|"):
                end += 1
            found.append((i, end))
            i = end
        else:
            i += 1
    return found


def bench_tables(study: Path, smoothness_episodes: int | None = None, last: int = 1) -> list[list[str]]:
    """The study's tables as `bench table` (and `bench smoothness`) print them, each as its lines."""
    variants = [*VARIANTS, *([["--last", str(last)], ["--intervals", "--last", str(last)]] if last > 1 else [])]
    commands = [["table", str(study), "--done", *extra] for extra in variants]
    if smoothness_episodes:
        commands.append(["smoothness", str(study), "--episodes", str(smoothness_episodes)])
    out = []
    for command in commands:
        done = subprocess.run([sys.executable, "-m", "bench.cli", *command], capture_output=True, text=True)
        if done.returncode == 2:  # a user error, e.g. no run with timing yet: that table stays as it is
            print(f"refresh: skipped `bench {' '.join(command)}`: {done.stderr.strip()}", file=sys.stderr)
            continue
        done.check_returncode()
        text = done.stdout.splitlines()
        out += [text[a:b] for a, b in tables(text)]
    return out


def project(table: list[str], keep: list[str]) -> list[str]:
    index = [columns(table[0]).index(c) for c in keep]
    rows = [columns(line) for line in [table[0], *table[2:]]]
    body = ["| " + " | ".join(row[i] for i in index) + " |" for row in rows]
    return [body[0], "|" + "---|" * len(keep), *body[1:]]


def runs_table(study: Path) -> list[str]:
    pinned = {hashlib.sha256(p.read_bytes()).hexdigest() for p in (study / "bases").glob("*.pt")}
    groups: dict[tuple[str, str], dict[tuple[str, str], list[int]]] = defaultdict(lambda: defaultdict(list))
    success: dict[tuple[str, str], dict[int, str]] = defaultdict(dict)
    for run, evals in scan_runs(study):  # the runs `bench table --done` counts
        if run["status"] != "done":
            continue
        info = rundir.read_json(Path(run["run_dir"]) / rundir.INFO)
        weights = "B2" if (info.get("base_policy") or {}).get("sha256") in pinned else "B1"
        commit = (info.get("provenance") or {}).get("git_commit", "?")[:7]
        group = (run["method"], run["variant"])
        groups[group][(commit, weights)].append(run["seed"])
        first, last = (float(evals[i]["success_once"]) for i in (0, -1))
        success[group][run["seed"]] = f"{run['seed']}: {first:.2f} -> {last:.2f}"
    lines = ["| group | runs | commit recorded in run.json, base weights (seeds) | success by seed, step 0 -> final |",
             "|---|---|---|---|"]
    for group, by in sorted(groups.items()):
        parts = [f"{c}, {w} (seeds {', '.join(map(str, sorted(s)))})"
                 for (c, w), s in sorted(by.items(), key=lambda kv: min(kv[1]))]
        seeds = "; ".join(success[group][seed] for seed in sorted(success[group]))
        lines.append(f"| {group[0]} ({group[1]}) | {sum(map(len, by.values()))} | {'; '.join(parts)} | {seeds} |")
    return lines


def seed_blocks(lines: list[str], study: Path) -> list[str]:
    """Each fenced block after a line that names `scripts/study_seeds.py` for this study, refilled."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from study_seeds import seed_lines

    out, i = [], 0
    while i < len(lines):
        out.append(lines[i])
        if "scripts/study_seeds.py" in lines[i] and "--" not in lines[i].split("study_seeds.py", 1)[1].split("`")[0]:
            j = i + 1
            while j < len(lines) and not lines[j].startswith("```"):
                out.append(lines[j])
                j += 1
            end = next((k for k in range(j + 1, len(lines)) if lines[k].startswith("```")), None)
            if j < len(lines) and end is not None:
                out += [lines[j], *seed_lines(study), lines[end]]
                i = end + 1
                continue
            i = j
            continue
        i += 1
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("study", type=Path)
    parser.add_argument("--runs-table", action="store_true")
    parser.add_argument("--smoothness", type=int, metavar="EPISODES", help="refresh the bench smoothness table too")
    parser.add_argument("--last", type=int, default=1, metavar="K",
                        help="also the tables by each run's mean of its last K evaluations")
    args = parser.parse_args()
    readme = args.study / "README.md"
    lines = readme.read_text().splitlines()
    fresh = bench_tables(args.study, args.smoothness, args.last)
    for first, end in reversed(tables(lines)):
        keep = columns(lines[first])
        if args.runs_table and keep[:2] == ["group", "runs"]:
            lines[first:end] = runs_table(args.study)
            continue
        match = [t for t in fresh if set(keep) <= set(columns(t[0]))]
        if match:
            lines[first:end] = project(match[0], keep)
    lines = seed_blocks(lines, args.study)
    tmp = readme.with_suffix(".md.tmp")
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(readme)


if __name__ == "__main__":
    main()
