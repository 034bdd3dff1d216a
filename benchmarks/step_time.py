"""Training-step time of a preset across source trees, interleaved (ABAB), alone on the machine.

Each tree is a checkout of this package (for example ``git worktree add /tmp/old <commit>``); every
round runs ``catok train --steps N --no-eval`` once per tree, in turn, so that a drift in the
machine's load touches every tree alike. The time per run is the wall clock of the training loop
(from the run's log.jsonl: ``elapsed_s`` at the last step), so interpreter start-up and data loading
are not counted.

    python benchmarks/step_time.py --trees before=/tmp/old,after=. --steps 300 --rounds 2 \
        --out benchmarks/results/step_time

Writes OUT.json (every run, machine, threads, load average at start and end, steps, versions)
and OUT.md (mean seconds per 100 steps per tree, and each tree against the first).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def git_rev(tree: Path) -> str | None:
    try:
        out = subprocess.run(
            ["git", "-C", str(tree), "rev-parse", "--short", "HEAD"], capture_output=True, text=True
        )
    except OSError:
        return None
    if out.returncode:
        return None
    dirty = subprocess.run(["git", "-C", str(tree), "status", "--porcelain", "--untracked-files=no"],
                           capture_output=True, text=True).stdout.strip()
    return out.stdout.strip() + ("+changes" if dirty else "")


def one_run(tree: Path, args: argparse.Namespace, work: Path) -> dict:
    out = work / f"run-{time.monotonic_ns()}"
    env = {**os.environ, "PYTHONPATH": str(tree / "src")}
    cmd = [sys.executable, "-m", "catok.cli", "train", "--data", args.data, "--preset", args.preset,
           "--steps", str(args.steps), "--out", str(out), "--threads", str(args.threads), "--no-eval"]
    start = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - start
    if proc.returncode:
        raise SystemExit(f"{' '.join(cmd)} failed in {tree}:\n{proc.stderr[-2000:]}")
    log = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines() if line.strip()]
    last = [r for r in log if "elapsed_s" in r][-1]
    if last["step"] != args.steps:
        raise SystemExit(f"{tree}: the run stopped at step {last['step']}, expected {args.steps}")
    return {"wall_s": wall, "loop_s": float(last["elapsed_s"]), "steps": int(last["step"])}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--trees", required=True, help="NAME=PATH,NAME=PATH (the first is the reference)")
    p.add_argument("--preset", default="small")
    p.add_argument("--data", default="metaworld-mt10")
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "step_time"))
    args = p.parse_args(argv)
    trees = []
    for item in args.trees.split(","):
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise SystemExit(f"--trees: expected NAME=PATH, got {item!r}")
        tree = Path(path).resolve()
        if not (tree / "src" / "catok" / "__init__.py").is_file():
            raise SystemExit(f"--trees: {tree} holds no src/catok package")
        trees.append((name, tree))
    if args.steps < 1 or args.rounds < 1:
        raise SystemExit(f"--steps and --rounds must be positive, got {args.steps} and {args.rounds}")

    load_start = os.getloadavg()
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            for name, tree in trees:
                res = one_run(tree, args, Path(tmp))
                runs.append({"tree": name, "round": r, **res})
                print(f"round {r} {name}: {res['loop_s']:.1f} s for {res['steps']} steps", flush=True)
    load_end = os.getloadavg()

    sys.path.insert(0, str(ROOT / "src"))
    from catok.metrics import machine_info

    summary = {}
    for name, tree in trees:
        loops = [x["loop_s"] for x in runs if x["tree"] == name]
        summary[name] = {
            "path_rev": git_rev(tree),
            "loop_s": loops,
            "s_per_100_steps": 100 * sum(loops) / len(loops) / args.steps,
        }
    ref = trees[0][0]
    result = {
        "command": "python benchmarks/step_time.py " + " ".join(sys.argv[1:] if argv is None else argv),
        "preset": args.preset,
        "data": args.data,
        "steps": args.steps,
        "rounds": args.rounds,
        "threads": args.threads,
        "loadavg_start": load_start,
        "loadavg_end": load_end,
        "machine": machine_info(),
        "runs": runs,
        "summary": summary,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(result, indent=2) + "\n")
    lines = [
        f"# Training-step time: `{args.preset}` on {args.data}, {args.steps} steps per run, "
        f"{args.threads} threads, {args.rounds} interleaved rounds",
        "",
        f"Load average {load_start[0]:.2f} at the start, {load_end[0]:.2f} at the end. Time of the training "
        "loop (log.jsonl `elapsed_s`), no validation.",
        "",
        f"| tree | revision | seconds per run | s per 100 steps | against {ref} |",
        "|---|---|---|---|---|",
    ]
    for name, _ in trees:
        s = summary[name]
        ratio = s["s_per_100_steps"] / summary[ref]["s_per_100_steps"]
        lines.append(
            f"| {name} | {s['path_rev']} | " + " / ".join(f"{x:.1f}" for x in s["loop_s"])
            + f" | {s['s_per_100_steps']:.2f} | {ratio:.2f}x |"
        )
    m = result["machine"]
    lines += ["", f"Machine: {m['platform']}, {m['cpu_count']} CPUs, torch {m['torch']}, "
              f"python {m['python']}."]
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print(f"wrote {out.with_suffix('.json')} and {out.with_suffix('.md')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
