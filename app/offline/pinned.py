"""The pinned process ``model build-default`` builds the shipped default mapping in: an
environment that holds torch, MKL and NumPy to the kernels every x86-64 runs, so that the file
is the same on every machine; its runner relays the child's output and stops it cleanly."""

from __future__ import annotations

import codecs
import contextlib
import os
import signal
import subprocess
import sys
import tempfile
import threading
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TextIO

from app.errors import CommandError

# What torch's CPU build picks by the CPU it runs on, pinned for the default's build so that its
# file is the same on every x86-64 machine (the measurements: docs/mapping.md, "The default
# mapping"). ATen reads ATEN_CPU_CAPABILITY when torch is imported, hence a process of its own.
PINNED_ENV: dict[str, str] = {
    # ATen's baseline kernels, which every x86-64 runs: the AVX2 build (also what an AVX-512
    # CPU runs for this network) fuses multiply-adds and sums in other lanes
    "ATEN_CPU_CAPABILITY": "default",
    # MKL (every Linear's matrix products) in its reproducible branch; COMPATIBLE is the one
    # MKL honours on every x86-64 (asked for AVX2 on an AMD CPU, it falls back to AUTO)
    "MKL_CBWR": "COMPATIBLE",
    # one thread: a multi-threaded kernel sums in another order
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
}


# The caller's choices of instruction sets, dropped from the build's environment: the pins
# above replace the rest (and oneDNN is switched off in the build, see check_pinned).
CAPABILITY_VARS = frozenset(
    {
        "MKL_ENABLE_INSTRUCTIONS",
        "MKL_DEBUG_CPU_TYPE",
        "ONEDNN_MAX_CPU_ISA",
        "DNNL_MAX_CPU_ISA",
        "ONEDNN_CPU_ISA_HINTS",
        "DNNL_CPU_ISA_HINTS",
        "NPY_ENABLE_CPU_FEATURES",
        "OPENBLAS_CORETYPE",
    }
)


STOP_GRACE_S = 10.0  # for the build process to remove its temporary dataset after a Ctrl-C


def pinned_environment(environ: Mapping[str, str]) -> dict[str, str]:
    """The environment of the build process: ``environ`` without its choices of instruction
    sets, with :data:`PINNED_ENV`, and NumPy (the simulation, the features) held to its
    baseline: none of the code paths it dispatches to by the CPU."""
    import numpy as np

    env = {k: v for k, v in environ.items() if k not in CAPABILITY_VARS}
    env.update(PINNED_ENV)
    simd = np.show_config(mode="dicts").get("SIMD Extensions", {})
    env["NPY_DISABLE_CPU_FEATURES"] = " ".join(simd.get("found", []) + simd.get("not found", []))
    return env


def check_pinned() -> None:
    """In the build process: refuse to build unless the pins took effect (a torch that ignores
    ATEN_CPU_CAPABILITY, or --pinned-child given by hand), and keep oneDNN out: none of this
    network's kernels reaches it today, and it would pick its kernels by the CPU."""
    import torch

    wrong = [f"{k}={os.environ.get(k)}" for k, v in PINNED_ENV.items() if os.environ.get(k) != v]
    capability = torch.backends.cpu.get_cpu_capability()
    if capability != "DEFAULT":
        wrong.append(f"torch's CPU capability {capability}")
    if wrong:
        raise CommandError(
            "model build-default",
            f"the build process is not pinned ({', '.join(wrong)}): run it without --pinned-child",
        )
    torch.backends.mkldnn.enabled = False


def _relay(fd: int, stream: TextIO) -> None:
    """Copy what the build process writes to ``fd`` onto ``stream`` as it comes (progress bars
    redraw with carriage returns, so chunks, not lines)."""
    decoder = codecs.getincrementaldecoder("utf-8")(errors="replace")
    with open(fd, "rb", buffering=0) as pipe:
        while chunk := pipe.read(65536):
            # a closed or broken stream (piped into head): drain on, or the child would block
            with contextlib.suppress(OSError, ValueError):
                stream.write(decoder.decode(chunk))
                stream.flush()


def _stop(process: subprocess.Popen, grace: float) -> int:
    """Stop the build process and reap it; returns its exit status. SIGINT first, to its
    process group (its KeyboardInterrupt removes its temporary dataset), SIGKILL after
    ``grace`` seconds."""
    if process.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGINT)
        try:
            process.wait(timeout=grace)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(process.pid, signal.SIGKILL)
    return process.wait()


def build_in_pinned_process(out: Path, seed: int, device: str, force: bool) -> int:
    """Run this build again in a child process with :func:`pinned_environment`, and return
    its exit status (it prints its own errors, the project's way)."""
    from app.live.supervisor import PARENT_ENV

    argv = [sys.executable, "-m", "app.cli", "model", "build-default", "--out", str(out)]
    argv += ["--seed", str(seed), "--device", device, "--pinned-child"]
    argv += ["--force"] if force else []
    env = pinned_environment(os.environ)
    env[PARENT_ENV] = str(os.getpid())  # it dies with this process (die_with_parent)
    env["PYTHONUNBUFFERED"] = "1"  # its lines reach the terminal as they are written
    with tempfile.TemporaryDirectory(prefix="empathic-build-") as scratch:
        env["TMPDIR"] = scratch  # its simulated dataset: removed here, even if it was killed
        return run_child(argv, env)


def _interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def run_child(argv: list[str], env: dict[str, str]) -> int:
    """Run ``argv`` with its output relayed to this process's streams; returns its exit
    status. The child is stopped and reaped on every way out of here: after a Ctrl-C (or a
    SIGTERM, taken as one) it is interrupted in turn, and SIGKILLed after
    :data:`STOP_GRACE_S`."""
    from app.errors import EXIT_INTERRUPTED

    out_r, out_w = os.pipe()
    err_r, err_w = os.pipe()
    try:
        process = subprocess.Popen(
            argv,
            stdin=subprocess.DEVNULL,
            stdout=out_w,
            stderr=err_w,
            env=env,
            process_group=0,  # its own group: a Ctrl-C reaches this process, which stops it
        )
    except OSError as e:
        os.close(out_r)
        os.close(err_r)
        raise CommandError(argv[0], f"cannot start the build process ({e})") from None
    finally:
        os.close(out_w)
        os.close(err_w)
    relays = [
        threading.Thread(target=_relay, args=(fd, stream), daemon=True)
        for fd, stream in ((out_r, sys.stdout), (err_r, sys.stderr))
    ]
    # a SIGTERM would end this process at once, leaving the child to the kernel: take it as a
    # Ctrl-C (unless someone handles it already; handlers are set in the main thread only)
    term = threading.current_thread() is threading.main_thread()
    term = term and signal.getsignal(signal.SIGTERM) == signal.SIG_DFL
    interrupted = False
    try:
        if term:
            signal.signal(signal.SIGTERM, _interrupt)
        for relay in relays:
            relay.start()
        code = process.wait()
    except KeyboardInterrupt:
        interrupted = True
        code = _stop(process, STOP_GRACE_S)
    finally:
        _stop(process, 0.0)  # any other way out (a second Ctrl-C among them)
        for relay in relays:
            if relay.ident is not None:  # started
                relay.join()
        if term:
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if interrupted and code != EXIT_INTERRUPTED:
        raise KeyboardInterrupt  # it was killed before it could say so: main reports it
    if code < 0:
        raise CommandError(
            "model build-default",
            f"the build process (pid {process.pid}) was killed by"
            f" {signal.Signals(-code).name} before it finished",
        )
    return code
