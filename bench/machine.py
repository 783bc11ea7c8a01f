"""What a benchmark ran on, as the one line every table of bench/ carries.

Run: python bench/machine.py [--quick]   (the line, then the facts behind it as a table)

Timings only mean something next to the machine that made them: the same replay table reads
3885x real time on one 2-core machine and 654x on another. So every table a bench prints
starts with :func:`machine_line`: the CPU model, whether it has AVX2 and AVX-512, the cores
(all of them, and those this process may run on), torch's CPU capability (the kernels it
picked: only when torch is loaded, so call it after the work), the Python version and the
date. ``--quick`` is accepted (and changes nothing) so that every script here takes it.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import sys
from pathlib import Path

PREFIX = "machine: "  # how tests/test_bench.py finds the line


def _cpuinfo() -> dict[str, str]:
    """The first processor's fields of /proc/cpuinfo (Linux), or nothing."""
    fields: dict[str, str] = {}
    try:
        text = Path("/proc/cpuinfo").read_text(errors="replace")
    except OSError:
        return fields
    for line in text.splitlines():
        if not line.strip():
            if fields:
                break  # the first processor is enough: they are alike
            continue
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
    return fields


def machine_facts() -> dict[str, str]:
    """The line's facts by name (as strings, "unknown" where this platform does not tell)."""
    info = _cpuinfo()
    model = (
        info.get("model name") or info.get("Model") or info.get("Hardware")
        or platform.processor() or platform.machine() or "unknown"
    )  # fmt: skip
    flags = info.get("flags", info.get("Features", ""))
    if flags:
        names = set(flags.split())
        avx2 = "yes" if "avx2" in names else "no"
        avx512 = "yes" if any(f.startswith("avx512") for f in names) else "no"
    else:
        avx2 = avx512 = "unknown"
    try:
        usable = str(len(os.sched_getaffinity(0)))
    except AttributeError:  # not on this platform (macOS, Windows)
        usable = "unknown"
    torch = sys.modules.get("torch")
    if torch is None:
        capability = "not loaded"
    else:
        kernels = torch.backends.cpu.get_cpu_capability()  # what torch dispatches to here
        capability = f"{torch.__version__}, CPU capability {kernels}"
    return {
        "cpu": model,
        "avx2": avx2,
        "avx512": avx512,
        "cpu_count": str(os.cpu_count() or "unknown"),
        "affinity": usable,
        "torch": capability,
        "python": platform.python_version(),
        "date": datetime.date.today().isoformat(),
    }


def machine_line() -> str:
    """``machine: <cpu>; AVX2 yes, AVX-512 no; 2 cores, 2 in affinity; torch 2.13.0+cpu, CPU
    capability AVX2; Python 3.11.7; 2026-01-31``: print it right above each table."""
    f = machine_facts()
    return (
        f"{PREFIX}{f['cpu']}; AVX2 {f['avx2']}, AVX-512 {f['avx512']}; {f['cpu_count']} cores,"
        f" {f['affinity']} in affinity; torch {f['torch']}; Python {f['python']}; {f['date']}"
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="accepted; changes nothing")
    parser.parse_args()
    print(machine_line())
    facts = machine_facts()
    width = max(map(len, facts))
    print(f"{'fact':<{width}}  value")
    for name, value in facts.items():
        print(f"{name:<{width}}  {value}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
