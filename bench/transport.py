"""What the protection of a session costs: the bus's share of event -> belief latency over
each transport a session can use.

Run: python bench/transport.py [--messages N] [--quick]

A session's per-event path crosses the bus twice through its hub: the frame source's frames
go to the agent, and the agent's belief update goes to everyone else. This bench times exactly
that path, with the session's own messages and encoders, for each transport:

- ``tcp loopback``: a hub (a zenoh router) on ``tcp/127.0.0.1``, plain;
- ``unix socket``: the hub on a unix socket in a 0700 folder (``empathic online``'s default);
- ``mTLS + ACL``: the hub on ``tls/127.0.0.1`` with the study's certificates (``empathic keys``)
  and the access control of ``empathic node hub --tls`` (every message checked against the
  sender's and the receiver's role).

A frame-source client (role ``reaction``) publishes a 30-frame batch on ``camera/frames``; an
agent client in another process (role ``agent``) decodes it and answers with a ``belief`` on
``agent/belief``; an observer client (role ``recorder``) receives the belief. Reported: the
wall time from the batch's publication to the belief's arrival, p50 and p99 over
``--messages`` batches sent one at a time. The learner's own time is left out (it does not
depend on the transport: ``bench/online.py`` measures it, 2.1 ms median in a session).
``--quick``: 30 messages per transport, a smoke test.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine_line

ROOT = Path(__file__).resolve().parents[1]
SESSION = "bench-transport"
FRAMES_PER_BATCH = 30  # one second of a 30 fps webcam


def _bus(keys: str | None, role: str, endpoint: str):
    """A client of the hub at ``endpoint``, certified as ``role`` when there are keys."""
    from app.live.bus import BusConfig

    return BusConfig(connect=(endpoint,), tls=keys, role=role)


def _agent(transport: str, endpoint: str, keys: str | None) -> int:
    """The agent's side, in its own process: each frames batch in, one belief out."""
    from app.live.bus import Publishers, open_session
    from app.live.protocol import BeliefState, Decoder, Keys, encode

    k = Keys(SESSION)
    session = open_session(_bus(keys, "agent", endpoint))
    pubs = Publishers(session)
    decoder = Decoder(SESSION)
    uniform = tuple([1 / 6] * 6)
    seq = [0]

    def on_frames(sample) -> None:
        frames = decoder.decode("frames", sample.payload.to_bytes())
        if frames is None:
            return
        seq[0] += 1
        belief = BeliefState(
            step=seq[0], events=seq[0], probs=uniform, entropy=1.79, map=0, ranking=0,
            tied=(0, 1, 2, 3, 4, 5), seq=seq[0],
        )  # fmt: skip
        pubs.put(k.belief, encode(belief, SESSION))

    sub = session.declare_subscriber(k.frames, on_frames)
    token = session.liveliness().declare_token(k.alive("agent"))
    sys.stdin.read()  # until the bench closes our stdin
    token.undeclare()
    sub.undeclare()
    pubs.close()
    session.close()
    return 0


def _batches(n: int) -> list[bytes]:
    """``n`` frames batches as a webcam source sends them: tracked faces, 30 fps."""
    from app.live.protocol import encode_frames
    from reaction.schema import Frame

    rng = np.random.default_rng(0)
    out, i = [], 0
    for _ in range(n):
        frames = []
        for _ in range(FRAMES_PER_BATCH):
            pose = np.r_[0.0, 0.0, 500.0, rng.normal(0, 0.02, 3)]
            au_r, au_c = rng.uniform(0, 2, 17), rng.integers(0, 2, 18) * 1.0
            frames.append(Frame(i / 30, True, pose, au_r, au_c, confidence=0.95))
            i += 1
        out.append(encode_frames(frames, SESSION, source=1))
    return out


def measure(transport: str, messages: int, work: Path) -> list[float]:
    from app.live import security
    from app.live.bus import BusConfig, Publishers, free_loopback_port, open_session
    from app.live.protocol import Decoder, Keys

    keys = None
    if transport == "unix":
        endpoint = f"unixsock-stream/{work / 'hub.sock'}"
    elif transport == "tcp":
        endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    else:
        keys = str(work / "keys")
        security.init_keys(keys)
        for role in ("hub", "reaction", "agent", "recorder"):
            security.issue_keys(keys, role)
        endpoint = f"tls/127.0.0.1:{free_loopback_port()}"
    guard = SESSION if keys else None  # the hub's access control needs certificates
    hub_config = BusConfig(
        mode="router", listen=(endpoint,), tls=keys, role="hub", guard_session=guard
    )
    k = Keys(SESSION)
    hub = open_session(hub_config)
    source = observer = agent = None
    try:
        agent = subprocess.Popen(
            [sys.executable, __file__, "--agent", transport, endpoint, keys or "-"],
            cwd=ROOT, stdin=subprocess.PIPE, text=True,
        )  # fmt: skip
        source = open_session(_bus(keys, "reaction", endpoint))
        observer = open_session(_bus(keys, "recorder", endpoint))
        arrived = threading.Event()
        decoder = Decoder(SESSION)

        def on_belief(sample) -> None:
            if decoder.decode("belief", sample.payload.to_bytes()) is not None:
                arrived.set()

        sub = observer.declare_subscriber(k.belief, on_belief)
        deadline = time.monotonic() + 60
        while not list(observer.liveliness().get(k.alive("agent"), timeout=1.0)):
            if time.monotonic() > deadline:
                raise SystemExit(f"{transport}: the agent process never joined")
        pubs = Publishers(source)
        pub = pubs.publisher(k.frames)
        while not pub.matching_status.matching:
            time.sleep(0.02)
        batches = _batches(messages + 10)
        times = []
        for i, payload in enumerate(batches):
            arrived.clear()
            t0 = time.perf_counter()
            pub.put(payload)
            if not arrived.wait(10.0):
                raise SystemExit(f"{transport}: no belief for batch {i}")
            if i >= 10:  # the first ones warm the links and caches up
                times.append((time.perf_counter() - t0) * 1e3)
        sub.undeclare()
        pubs.close()
        return times
    finally:
        if agent is not None:
            with contextlib.suppress(OSError):
                agent.stdin.close()
            try:
                agent.wait(timeout=10)
            except subprocess.TimeoutExpired:
                agent.kill()
                agent.wait()
        for s in (source, observer, hub):
            if s is not None:
                with contextlib.suppress(Exception):
                    s.close()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--messages", type=int, default=2000, help="batches per transport")
    ap.add_argument("--quick", action="store_true", help="30 batches per transport")
    ap.add_argument("--agent", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.agent:
        transport, endpoint, keys = args.agent
        return _agent(transport, endpoint, None if keys == "-" else keys)
    n = 30 if args.quick else args.messages
    rows = []
    with tempfile.TemporaryDirectory(prefix="empathic-bench-") as tmp:
        os.chmod(tmp, 0o700)
        for transport, name in (("tcp", "tcp loopback"), ("unix", "unix socket"),
                                ("mtls", "mTLS + ACL (loopback)")):  # fmt: skip
            work = Path(tmp) / transport
            work.mkdir(mode=0o700)
            times = measure(transport, n, work)
            rows.append((name, np.percentile(times, 50), np.percentile(times, 99), len(times)))
    print(machine_line())
    print()
    print(
        f"frames batch ({FRAMES_PER_BATCH} frames) -> the agent -> its belief at an observer,"
        " through the session's hub (wall ms; the learner's own time excluded)"
    )
    print()
    print("| transport | p50 | p99 | batches | p50 vs tcp |")
    print("|---|---|---|---|---|")
    base = rows[0][1]
    for name, p50, p99, count in rows:
        print(f"| {name} | {p50:.3f} ms | {p99:.3f} ms | {count} | {p50 / base:.2f}x |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
