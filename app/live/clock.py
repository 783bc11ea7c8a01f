"""Session clocks and the measurement of the camera-to-game clock offset.

Every node keeps time with a :class:`SessionClock`: seconds since its own origin, advancing
at ``time_scale`` times real time, so a session at ``--time-scale 20`` behaves as in real time
apart from the clock. The game clock is the one steps and events are stamped with; a frame
source stamps frames with its own (camera) clock and measures the offset between the two by
querying the game's ``game/clock`` queryable (Cristian's algorithm: the reply's game time is
taken as the game time at the midpoint of the round trip; of several queries the one with the
shortest round trip wins, and its error is at most half that round trip).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

from reaction.sources import CameraClock


class SessionClock(CameraClock):
    """Seconds since the clock was made, times ``time_scale``, plus ``origin``: the frame
    sources' camera clock (one reading rule for every clock of a session), plus the
    conversion to real time the game's scheduling needs."""

    def real_seconds(self, session_seconds: float) -> float:
        """How long ``session_seconds`` of this clock take in real time."""
        return session_seconds / self.time_scale

    def set(self, t: float) -> None:
        """Read ``t`` now and run on from there: a lockstep game holds its clock while it
        waits for a late action, so game time never depends on how fast the machine is."""
        self.start = time.monotonic() - (t - self.origin) / self.time_scale


@dataclass(frozen=True)
class OffsetEstimate:
    offset: float  # local clock minus remote clock
    rtt: float  # round trip of the winning query, in local-clock seconds
    local_t: float  # local clock at the winning query's midpoint


def estimate_offset(
    local_now: Callable[[], float], query_remote: Callable[[], float | None], tries: int = 5
) -> OffsetEstimate | None:
    """Cristian's algorithm over ``tries`` queries; None if no query was answered.

    ``query_remote()`` returns the remote clock's reading (or None on no answer)."""
    best: OffsetEstimate | None = None
    for _ in range(tries):
        t0 = local_now()
        remote = query_remote()
        t1 = local_now()
        if remote is None:
            continue
        mid = (t0 + t1) / 2
        est = OffsetEstimate(offset=mid - remote, rtt=t1 - t0, local_t=mid)
        if best is None or est.rtt < best.rtt:
            best = est
    return best
