"""Live sessions over seeds. Run: python bench/online_seeds.py [--seeds 10] [--steps 200] [--quick]

Runs ``empathic online --headless --time-scale X --source S --seed N --steps 200`` for each seed
and each source (``sim``: the simulated participant; ``flat``: one whose reactions carry no
information, the control) and prints, per seed, the episode's return, the final MAP ranking's
Kendall tau against the true ranking (fair ties) and the fallbacks (steps whose action missed
its deadline); then per source how many sessions ended with a positive return and with tau = 1.
The thesis (5.2): 9 of 10 online sessions with real participants ended with a positive return.
``--markdown`` prints the summary as the README's table. Everything is read back from each
session folder's ``steps.csv`` (its last row: ``earnings``, ``tau``; ``fallback`` summed).
``--quick``: one seed of 20 steps per source, a smoke test whose figures mean little.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
import tempfile
import time
from pathlib import Path

# the sibling benchmark's process handling and the machine line every table carries (bench/
# is scripts, not a package)
sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine_line
from online import run_online


def read_session(out: Path) -> dict:
    with open(out / "steps.csv", newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise RuntimeError(f"{out / 'steps.csv'}: no step recorded")
    last = rows[-1]
    return {
        "steps": int(last["step"]),
        "return": float(last["earnings"]),
        "tau": float(last["tau"]) if last["tau"] else math.nan,
        "map": int(last["map"]) if last["map"] else None,
        "events": int(last["events"]) if last["events"] else 0,
        "fallbacks": sum(r["fallback"] == "1" for r in rows),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, default=10, help="seeds 0..N-1 (default 10)")
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=200, help="steps per session (200)")
    parser.add_argument("--time-scale", type=float, default=20.0, help="(default 20)")
    parser.add_argument(
        "--sources", default="sim,flat", help="comma-separated --source values (sim,flat)"
    )
    parser.add_argument(
        "--policy", choices=("map", "thompson"), default="map", help="the agent's policy (map)"
    )
    parser.add_argument("--model", default="default", help="the reaction mapping (default)")
    parser.add_argument("--out", type=Path, default=None, help="keep the session folders here")
    parser.add_argument("--timeout", type=float, default=300.0, help="per session, real s")
    parser.add_argument("--markdown", action="store_true", help="also print the README table")
    parser.add_argument("--quick", action="store_true", help="1 seed, 20 steps: a smoke test")
    args = parser.parse_args()
    if args.quick:
        args.seeds, args.steps = 1, 20

    root = args.out or Path(tempfile.mkdtemp(prefix="bench-seeds-"))
    sources = [s for s in args.sources.split(",") if s]
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    results: dict[str, list[dict]] = {s: [] for s in sources}
    print(machine_line())
    print(f"{'source':<7} {'seed':>4} {'return':>7} {'tau':>6} {'events':>6} {'fallbacks':>9}"
          f" {'wall s':>6}")  # fmt: skip
    for source in sources:
        for seed in seeds:
            out = root / f"{source.replace(':', '_')}-{args.policy}-seed{seed}"
            options = [
                "--headless", "--time-scale", str(args.time_scale), "--source", source,
                "--seed", str(seed), "--steps", str(args.steps), "--policy", args.policy,
                "--model", args.model,
            ]  # fmt: skip
            t0 = time.monotonic()
            code, text, _ = run_online(options, out, args.timeout)
            wall = time.monotonic() - t0
            if code != 0:
                print(f"{source:<7} {seed:>4} failed (exit {code}): {text.strip()[-300:]}")
                results[source].append({"failed": True})
                continue
            r = read_session(out)
            results[source].append(r)
            print(f"{source:<7} {seed:>4} {r['return']:>+7g} {r['tau']:>+6.2f} {r['events']:>6}"
                  f" {r['fallbacks']:>9} {wall:>6.1f}", flush=True)  # fmt: skip

    print()
    summary = []
    for source in sources:
        ok = [r for r in results[source] if not r.get("failed")]
        positive = sum(r["return"] > 0 for r in ok)
        tau1 = sum(r["tau"] == 1.0 for r in ok)
        mean_ret = sum(r["return"] for r in ok) / len(ok) if ok else math.nan
        fallbacks = sum(r["fallbacks"] for r in ok)
        failed = len(results[source]) - len(ok)
        summary.append((source, len(ok), positive, tau1, mean_ret, fallbacks, failed))
        print(f"--source {source}: positive return {positive}/{len(ok)}, MAP tau = 1"
              f" {tau1}/{len(ok)}, mean return {mean_ret:+.1f}, {fallbacks} fallbacks in all"
              + (f", {failed} sessions FAILED" if failed else ""))  # fmt: skip
    if args.markdown:
        print(f"\n{machine_line()}")
        print(f"{args.seeds} seeds x {args.steps} steps, `--time-scale {args.time_scale:g}`:\n")
        print("| `--source` | positive return | MAP ranking tau = 1 | mean return | fallbacks |")
        print("|---|---|---|---|---|")
        for source, n, positive, tau1, mean_ret, fallbacks, _ in summary:
            print(f"| `{source}` | {positive}/{n} | {tau1}/{n} | {mean_ret:+.1f} | {fallbacks} |")
    print(f"\nsession folders: {root}")
    return 0 if all(s[6] == 0 for s in summary) else 1


if __name__ == "__main__":
    sys.exit(main())
