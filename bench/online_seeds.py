"""How well the live loop learns, over seeds. Run: python bench/online_seeds.py [--quick]

Runs whole ``empathic online --headless`` sessions (lockstep: each is the same on every run and
at any speed, so ``--time-scale`` only sets how fast it goes) for each seed and each row of
configurations, and prints per row: sessions with a positive return and ending on the true
ranking (MAP tau = 1), each with a 95% interval (Wilson), those ending on the reversed ranking
(tau = -1: the agent then drives into every parked car), the mean return with a 95% interval
(Student's t), and the steps that fell back or decisions taken without the frame source's sync
(either would make a session irreproducible; both should be 0).

Rows (``--rows``):

- ``sim/map``, ``sim/thompson``, ``flat/map``: the default population, the packaged mapping;
  ``flat`` is the control, whose reactions carry no information;
- ``second-sim/map``, ``second-sim/thompson``, ``second-flat/map``: participants of the
  ``second`` population (docs/dataset.md), which the packaged mapping never saw, read by a
  mapping trained the packaged way on a ``second`` dataset (``--second-model``, or built into
  ``--work`` on first use: a 17 x 3 dataset with seed 7, dropout 0.3, 4 runs as an ensemble);
- extra agent options for a row after a colon, e.g. ``sim/map:--likelihood-weight=0.5``.

``--twice`` runs every session a second time and checks that steps.csv, the belief trace and
the predictions are identical (less their wall-clock columns). The thesis (5.2): 9 of 10 online
sessions with real participants ended with a positive return. ``--markdown`` prints the README's
table. ``--quick``: two seeds of 30 steps, rows sim/map and flat/map: a smoke test.
"""

from __future__ import annotations

import argparse
import csv
import math
import re
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

# the sibling benchmark's process handling and the machine line every table carries (bench/
# is scripts, not a package)
sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine_line
from online import ROOT, run_online

from app.live.recorder import reproducible_record

DEFAULT_ROWS = "sim/map,sim/thompson,flat/map,second-sim/map,second-sim/thompson,second-flat/map"


@dataclass(frozen=True)
class Row:
    """One configuration: the frame source, the policy, the population, extra options."""

    label: str
    source: str
    policy: str
    second: bool
    extra: tuple[str, ...] = ()

    @classmethod
    def parse(cls, text: str) -> Row:
        head, _, extra = text.partition(":")
        source, _, policy = head.partition("/")
        second = source.startswith("second-")
        source = source.removeprefix("second-")
        if source not in ("sim", "flat") or policy not in ("map", "thompson"):
            raise SystemExit(f"--rows: {text!r} is not [second-]sim|flat/map|thompson[:OPTIONS]")
        return cls(text, source, policy, second, tuple(o for o in extra.split(",") if o))


@dataclass
class Result:
    sessions: list[dict] = field(default_factory=list)
    failed: int = 0
    differ: int = 0  # sessions whose second run was not identical


def read_session(out: Path) -> dict:
    with open(out / "steps.csv", newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise RuntimeError(f"{out / 'steps.csv'}: no step recorded")
    last = rows[-1]
    log = (out / "events.log").read_text(errors="replace")
    unsynced = sum(int(n) for n in re.findall(r"lockstep, (\d+) decisions without their sync", log))
    return {
        "steps": int(last["step"]),
        "return": float(last["earnings"]),
        "tau": float(last["tau"]) if last["tau"] else math.nan,
        "events": int(last["events"]) if last["events"] else 0,
        "fallbacks": sum(r["fallback"] == "1" for r in rows),
        "unsynced": unsynced,
    }


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The 95% Wilson score interval of a proportion k/n."""
    if n == 0:
        return math.nan, math.nan
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def frac(k: int, n: int) -> str:
    """``k/n (low-high)``: a count and its proportion's 95% interval."""
    a, b = wilson(k, n)
    return f"{k}/{n} ({a:.2f}-{b:.2f})"


def mean_interval(values: list[float]) -> tuple[float, float, float]:
    """Mean and its 95% Student-t interval."""
    from scipy import stats

    n = len(values)
    if n == 0:
        return math.nan, math.nan, math.nan
    mean = sum(values) / n
    if n < 2:
        return mean, math.nan, math.nan
    sd = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1))
    half = float(stats.t.ppf(0.975, n - 1)) * sd / math.sqrt(n)
    return mean, mean - half, mean + half


def second_model(work: Path, given: Path | None) -> Path:
    """The mapping for the second population's rows: given, or trained once into ``work``
    the way the packaged one is (``empathic model build-default``'s recipe)."""
    if given is not None:
        return given
    model = work / "second-mapping.pt"
    if model.exists():
        return model
    data = work / "second-dataset"
    print(f"training a mapping on the second population into {model} (a few minutes)", flush=True)
    run = [sys.executable, "-m", "app.cli"]
    for cmd in (
        ["simulate-dataset", "--population", "second", "--participants", "17", "--episodes",
         "3", "--seed", "7", str(data), "--force"],
        ["train", str(data), "--out", str(model), "--dropout", "0.3", "--runs", "4",
         "--ensemble", "--force"],
    ):  # fmt: skip
        subprocess.run([*run, *cmd], cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
    return model


def options(row: Row, seed: int, args: argparse.Namespace, model: Path | None) -> list[str]:
    out = [
        "--headless", "--time-scale", str(args.time_scale), "--source", row.source,
        "--seed", str(seed), "--steps", str(args.steps), "--policy", row.policy,
    ]  # fmt: skip
    if row.second:
        out += ["--population", "second", "--model", str(model)]
    elif args.model != "default":
        out += ["--model", args.model]
    return out + list(row.extra)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, default=20, help="seeds 0..N-1 (default 20)")
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=200, help="steps per session (200)")
    parser.add_argument(
        "--time-scale", type=float, default=1000.0,
        help="(default 1000: a lockstep session is the same at any speed)",
    )  # fmt: skip
    parser.add_argument("--rows", default=DEFAULT_ROWS, help=f"(default {DEFAULT_ROWS})")
    parser.add_argument("--model", default="default", help="the mapping of the default rows")
    parser.add_argument("--second-model", type=Path, default=None, help="see above")
    parser.add_argument("--work", type=Path, default=None, help="sessions and models go here")
    parser.add_argument("--twice", action="store_true", help="check a second run is identical")
    parser.add_argument("--timeout", type=float, default=300.0, help="per session, real s")
    parser.add_argument("--markdown", action="store_true", help="also print the README table")
    parser.add_argument("--quick", action="store_true", help="2 seeds, 30 steps: a smoke test")
    args = parser.parse_args()
    if args.quick:
        args.seeds, args.steps, args.rows = 2, 30, "sim/map,flat/map"
    rows = [Row.parse(r) for r in args.rows.split(",") if r]
    work = args.work or Path(tempfile.mkdtemp(prefix="bench-seeds-"))
    model = second_model(work, args.second_model) if any(r.second for r in rows) else None
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    results = {r.label: Result() for r in rows}
    print(machine_line())
    print(f"{'row':<28} {'seed':>4} {'return':>7} {'tau':>6} {'events':>6} {'wall s':>6}")
    started = time.monotonic()
    for row in rows:
        res = results[row.label]
        for seed in seeds:
            out = work / f"{row.label.replace('/', '_').replace(':', '_')}-seed{seed}"
            t0 = time.monotonic()
            code, text, _ = run_online(options(row, seed, args, model), out, args.timeout)
            wall = time.monotonic() - t0
            if code != 0:
                print(f"{row.label:<28} {seed:>4} failed (exit {code}): {text.strip()[-300:]}")
                res.failed += 1
                continue
            r = read_session(out)
            res.sessions.append(r)
            again = ""
            if args.twice:
                code2, _, _ = run_online(options(row, seed, args, model), out.with_name(
                    out.name + "-again"), args.timeout)  # fmt: skip
                same = code2 == 0 and reproducible_record(out) == reproducible_record(
                    out.with_name(out.name + "-again")
                )
                res.differ += not same
                again = "  second run identical" if same else "  SECOND RUN DIFFERS"
            print(f"{row.label:<28} {seed:>4} {r['return']:>+7g} {r['tau']:>+6.2f}"
                  f" {r['events']:>6} {wall:>6.1f}{again}", flush=True)  # fmt: skip
    print(f"\n{machine_line()}")
    print(f"{args.seeds} seeds x {args.steps} steps a row, {time.monotonic() - started:.0f} s")
    head = (
        "| row | positive return | MAP tau = 1 | MAP tau = -1 | mean return (95% CI) |"
        " fallbacks, unsynced |" + (" second run |" if args.twice else "")
    )
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for row in rows:
        res = results[row.label]
        ok = res.sessions
        n = len(ok)
        pos = sum(r["return"] > 0 for r in ok)
        tau1 = sum(r["tau"] == 1.0 for r in ok)
        rev = sum(r["tau"] == -1.0 for r in ok)
        mean, lo, hi = mean_interval([r["return"] for r in ok])

        broke = sum(r["fallbacks"] for r in ok), sum(r["unsynced"] for r in ok)
        cells = [
            f"`{row.label}`", frac(pos, n), frac(tau1, n), f"{rev}/{n}",
            f"{mean:+.1f} ({lo:+.1f} to {hi:+.1f})", f"{broke[0]}, {broke[1]}",
        ]  # fmt: skip
        if args.twice:
            cells.append("identical" if not res.differ else f"{res.differ} differ")
        if res.failed:
            cells[0] += f" ({res.failed} FAILED)"
        lines.append("| " + " | ".join(cells) + " |")
    print("\n".join(lines) if args.markdown else "\n".join(lines[:1] + lines[2:]))
    print(f"\nsession folders: {work}")
    bad = any(r.failed or r.differ for r in results.values())
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
