"""Lab Streaming Layer outlets: a session's frames, game markers and belief for LabRecorder.

A lab records a participant's EEG or eye tracker with LabRecorder into one XDF file; with
``--lsl`` (``empathic online``, ``empathic collect``) the session adds three LSL streams to
it (pylsl, the optional extra ``empathic[lsl]``):

- ``<prefix>-frames`` (type ``Face``): the facial-feature frames as a regular-rate float32
  stream, nominally 30 Hz (times ``time_scale`` when the session clock runs faster), one
  channel per OpenFace column (``success``, ``confidence``, ``pose_*``, ``AU*_r``, ``AU*_c``;
  unit and type of each in the stream's ``desc/channels``). A frame without a tracked face
  has ``success`` 0 and NaN values, as in :class:`reaction.schema.FrameStream`.
- ``<prefix>-markers`` (type ``Markers``): one JSON string per game step, reward event and
  episode end (``{"kind": "step" | "event" | "end", ...}``), stamped with the moment the
  participant saw it. An event is published after its step, so markers can be out of
  timestamp order by up to one step; sort by timestamp to read them in time.
- ``<prefix>-belief`` (type ``Belief``): the agent's posterior as an irregular float64
  stream: the 6 ranking probabilities (labelled with the rankings, ``belief.HYPOTHESES``
  order) and the entropy.

Timestamps are LSL time (``pylsl.local_clock()``, this machine's monotonic clock, which
LabRecorder maps onto the other streams' clocks), computed at push time (:class:`ClockMap`):
each live step anchors the game clock (the step's game time was shown at its ``wall`` time,
so ``lsl = local_clock() - (time.time() - wall)``); an in-process game calls ``sync`` with
its clock's reading instead (a step without a wall anchors only the first time); any game time
``g`` maps to ``lsl_anchor + (g - g_anchor) / time_scale``; a frame's camera time ``c`` maps
through the measured offset (camera minus game clock) as the game time ``c - offset``.
Before the first step or offset a frame is stamped from its batch's arrival (the last frame
of the batch arrived now), a fallback that is late by the source's lag. Frame timestamps
never go back (a re-anchoring's jitter of a millisecond is clamped).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from app.errors import CommandError
from reaction.schema import (
    AU_C_COLUMNS,
    AU_R_COLUMNS,
    FPS,
    POSE_COLUMNS,
    Frame,
)

INSTALL_HINT = 'pip install "empathic[lsl]"'

FRAME_CHANNELS: tuple[tuple[str, str, str], ...] = (
    ("success", "bool", "Tracking"),
    ("confidence", "normalized", "Tracking"),
    *((c, "mm", "HeadPosition") for c in POSE_COLUMNS[:3]),
    *((c, "radians", "HeadRotation") for c in POSE_COLUMNS[3:]),
    *((c, "intensity_0_5", "ActionUnitIntensity") for c in AU_R_COLUMNS),
    *((c, "presence_0_1", "ActionUnitPresence") for c in AU_C_COLUMNS),
)
"""(label, unit, type) of each channel of the frames stream, in OpenFace's column order."""


def belief_channels() -> tuple[tuple[str, str, str], ...]:
    """(label, unit, type) of each channel of the belief stream."""
    from belief import HYPOTHESES

    return (
        *((str(h), "probability", "Posterior") for h in HYPOTHESES),
        ("entropy", "nats", "Entropy"),
    )


def load_pylsl() -> Any:
    """The pylsl module; a clear error when it (or its bundled liblsl) cannot load."""
    try:
        import pylsl
    except ImportError:
        raise CommandError("--lsl", f"pylsl is not installed ({INSTALL_HINT})") from None
    except (RuntimeError, OSError) as e:  # pylsl imports but finds no usable liblsl
        what = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise CommandError("--lsl", f"pylsl cannot load liblsl: {what} ({INSTALL_HINT})") from None
    return pylsl


# --- the clock mapping (pure logic) ----------------------------------------------------------


@dataclass
class ClockMap:
    """Maps game and camera times to LSL time, from anchors set as the session runs."""

    time_scale: float = 1.0
    game: tuple[float, float] | None = None  # (game_t, lsl_t) of the last step anchor
    offset: float | None = None  # camera clock minus game clock
    camera: tuple[float, float] | None = None  # (camera_t, lsl_t): the arrival fallback

    def anchor_game(self, game_t: float, lsl_t: float) -> None:
        self.game = (float(game_t), float(lsl_t))

    def game_to_lsl(self, game_t: float) -> float | None:
        if self.game is None:
            return None
        g0, l0 = self.game
        return l0 + (float(game_t) - g0) / self.time_scale

    def camera_to_lsl(self, camera_t: float) -> float | None:
        if self.offset is not None and self.game is not None:
            return self.game_to_lsl(float(camera_t) - self.offset)
        if self.camera is None:
            return None
        c0, l0 = self.camera
        return l0 + (float(camera_t) - c0) / self.time_scale


@dataclass(frozen=True)
class LslConfig:
    """What the outlets are called and how their clocks run (saved with the session)."""

    session: str
    time_scale: float = 1.0
    prefix: str = "empathic"
    fps: float = FPS  # the camera's nominal rate, in camera seconds

    def __post_init__(self) -> None:
        if not (self.time_scale > 0 and math.isfinite(self.time_scale)):
            raise CommandError("--time-scale", "must be a positive finite number")

    def name(self, stream: str) -> str:
        return f"{self.prefix}-{stream}"

    def source_id(self, stream: str) -> str:
        return f"{self.prefix}/{self.session}/{stream}"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def frame_rows(frames: Sequence[Frame]) -> np.ndarray:
    """(N, 43) float32 samples of ``frames``: success, confidence, pose, AU_r, AU_c; a lost
    face's values are NaN (whatever the frame carried), a missing confidence too."""
    out = np.full((len(frames), len(FRAME_CHANNELS)), np.nan, dtype=np.float32)
    for i, f in enumerate(frames):
        out[i, 0] = 1.0 if f.success else 0.0
        if f.confidence is not None:
            out[i, 1] = f.confidence
        if f.success:
            out[i, 2:] = np.concatenate([f.pose, f.au_r, f.au_c])
    return out


# --- the outlets -----------------------------------------------------------------------------


class LslMirror:
    """Three LSL outlets mirroring a session (module docstring). Push from one thread.

    ``push_frames`` takes frames on the camera clock; ``push_step``/``push_event`` game
    times; ``sync`` anchors the game clock (and the camera offset) where no step does (an
    in-process game calls it when it measures the offset); ``on_message`` takes the live
    protocol's messages as the session recorder decodes them. Call :meth:`close` at the end.
    """

    def __init__(self, session: str, *, time_scale: float = 1.0, prefix: str = "empathic"):
        self.config = LslConfig(session=session, time_scale=float(time_scale), prefix=prefix)
        self._lsl = load_pylsl()
        self.clock = ClockMap(self.config.time_scale)
        self._last_frame_t = -math.inf
        self._screens: dict[int, tuple[float, float]] = {}  # step -> (reward, earnings)
        self.counts = {"frames": 0, "markers": 0, "belief": 0}
        self._frames = self._outlet("frames", "Face", FRAME_CHANNELS, "float32", True)
        self._markers = self._outlet("markers", "Markers", (("marker", "json", "Marker"),),
                                     "string", False)  # fmt: skip
        self._belief = self._outlet("belief", "Belief", belief_channels(), "double64", False)

    # --- the streams --------------------------------------------------------------------
    def _outlet(
        self,
        stream: str,
        kind: str,
        channels: Sequence[tuple[str, str, str]],
        fmt: str,
        regular: bool,
    ) -> Any:
        lsl, cfg = self._lsl, self.config
        rate = cfg.fps * cfg.time_scale if regular else 0.0  # 0: LSL's irregular rate
        info = lsl.StreamInfo(
            cfg.name(stream),
            kind,
            len(channels),
            rate,
            getattr(lsl, f"cf_{fmt}"),
            cfg.source_id(stream),
        )
        desc = info.desc()
        chans = desc.append_child("channels")
        for label, unit, ctype in channels:
            ch = chans.append_child("channel")
            ch.append_child_value("label", label)
            ch.append_child_value("unit", unit)
            ch.append_child_value("type", ctype)
        acq = desc.append_child("acquisition")
        acq.append_child_value("manufacturer", "empathic")
        acq.append_child_value("session", cfg.session)
        acq.append_child_value("time_scale", repr(cfg.time_scale))
        acq.append_child_value(
            "clock",
            "LSL time of what the participant saw: game time mapped through the last step's"
            " anchor; camera time through the measured camera-game offset",
        )
        return lsl.StreamOutlet(info)

    def streams(self) -> list[dict[str, str]]:
        """Name, type and source_id of each outlet (what a LabRecorder predicate selects)."""
        kinds = {"frames": "Face", "markers": "Markers", "belief": "Belief"}
        cfg = self.config
        return [
            {"name": cfg.name(s), "type": t, "source_id": cfg.source_id(s)}
            for s, t in kinds.items()
        ]

    def describe(self) -> str:
        return "LSL outlets: " + ", ".join(
            f"{s['name']} ({s['type']}, source_id {s['source_id']})" for s in self.streams()
        )

    def summary(self) -> str:
        c = self.counts
        return f"LSL: pushed {c['frames']} frames, {c['markers']} markers and {c['belief']} beliefs"

    def now(self) -> float:
        return float(self._lsl.local_clock())

    def lsl_of_wall(self, wall: float) -> float:
        """LSL time of Unix time ``wall`` (this machine's clocks, read now)."""
        return self.now() - (time.time() - float(wall))

    # --- pushing ------------------------------------------------------------------------
    def sync(
        self, game_t: float, offset: float | None = None, *, wall: float | None = None
    ) -> None:
        """Game time ``game_t`` is now (or was at Unix time ``wall``); ``offset``: camera
        clock minus game clock, when measured."""
        self.clock.anchor_game(game_t, self.now() if wall is None else self.lsl_of_wall(wall))
        if offset is not None:
            self.clock.offset = float(offset)

    def push_frames(self, frames: Sequence[Frame], *, wall: float | None = None) -> None:
        """Frames on the camera clock (``wall``: when the batch arrived, default now)."""
        if not frames or self._frames is None:
            return
        if self.clock.camera_to_lsl(frames[-1].timestamp) is None:
            arrived = self.now() if wall is None else self.lsl_of_wall(wall)
            self.clock.camera = (float(frames[-1].timestamp), arrived)
        stamps = []
        for f in frames:
            t = max(self.clock.camera_to_lsl(f.timestamp), self._last_frame_t)  # type: ignore[type-var]
            stamps.append(t)
            self._last_frame_t = t
        self._frames.push_chunk(frame_rows(frames), stamps)
        self.counts["frames"] += len(frames)

    def push_marker(self, marker: dict[str, Any], lsl_t: float | None = None) -> None:
        """One JSON marker at LSL time ``lsl_t`` (default now)."""
        if self._markers is None:
            return
        text = json.dumps(marker, separators=(",", ":"), allow_nan=False)
        self._markers.push_sample([text], self.now() if lsl_t is None else lsl_t)
        self.counts["markers"] += 1

    def push_step(self, step: int, game_t: float, *, wall: float | None = None, **fields) -> None:
        """Game step ``step``, shown at game time ``game_t``: a marker. With ``wall`` (the
        Unix time it was shown, as the live game stamps it) it re-anchors the game clock;
        without, it anchors it (as now) only if nothing has: :meth:`sync` is more exact."""
        if wall is not None or self.clock.game is None:
            self.sync(game_t, wall=wall)
        marker = {"kind": "step", "step": int(step), "game_t": float(game_t), **fields}
        self.push_marker(marker, self.clock.game_to_lsl(game_t))

    def push_event(self, step: int, t: float, obj: str | None, reward: float, **fields) -> None:
        """Reward event of step ``step``: ``reward`` for ``obj`` shown at game time ``t``."""
        marker = {"kind": "event", "step": int(step), "t": float(t), "object": obj,
                  "reward": float(reward), **fields}  # fmt: skip
        self.push_marker(marker, self.clock.game_to_lsl(t))

    def push_belief(
        self,
        probs: Sequence[float],
        entropy: float | None = None,
        *,
        game_t: float | None = None,
        lsl_t: float | None = None,
    ) -> None:
        """The posterior (6 probabilities) and its entropy (computed when not given), at game
        time ``game_t`` or LSL time ``lsl_t`` (default now)."""
        if self._belief is None:
            return
        p = np.asarray(probs, dtype=np.float64)
        if p.shape != (6,):
            raise ValueError(f"a belief has 6 probabilities, got {p.shape}")
        if entropy is None:
            nz = p[p > 0]
            entropy = float(-(nz * np.log(nz)).sum())
        t = self.clock.game_to_lsl(game_t) if game_t is not None else lsl_t
        self._belief.push_sample([*p.tolist(), float(entropy)], self.now() if t is None else t)
        self.counts["belief"] += 1

    def on_message(self, kind: str, msg: Any, wall: float) -> None:
        """A live-protocol message (decoded by the recorder), received at Unix time ``wall``."""
        if kind == "screen":  # what the participant saw of a step: it comes before the step
            self._screens[msg.step] = (msg.reward, msg.earnings)
        elif kind == "step":
            d = msg.to_dict()
            for k in ("v", "kind", "step", "game_t"):
                d.pop(k)
            reward, earnings = self._screens.get(msg.step, (None, None))
            # its own wall: when it was shown
            self.push_step(msg.step, msg.game_t, reward=reward, earnings=earnings, **d)
        elif kind == "event":
            reward, _ = self._screens.pop(msg.step, (0.0, None))
            self.push_event(msg.step, msg.t, msg.object, reward, end=msg.end)
        elif kind == "end":
            t = self.clock.game_to_lsl(msg.game_t)
            self.push_marker(
                {"kind": "end", "steps": msg.steps, "game_t": msg.game_t, "reason": msg.reason},
                self.lsl_of_wall(wall) if t is None else t,
            )
        elif kind == "frames":
            self.push_frames(msg, wall=wall)
        elif kind == "offset":
            self.clock.offset = float(msg.offset)
        elif kind == "belief":
            self.push_belief(msg.probs, msg.entropy, lsl_t=self.lsl_of_wall(wall))

    # --- consumers and the end ----------------------------------------------------------
    def wait_for_consumers(self, timeout: float, stop: Callable[[], bool] = lambda: False) -> bool:
        """Wait up to ``timeout`` real seconds until every outlet has a consumer (e.g.
        LabRecorder recording it); False if not (or ``stop()`` said so)."""
        deadline = time.monotonic() + timeout
        outlets = [o for o in (self._frames, self._markers, self._belief) if o is not None]
        while not all(o.have_consumers() for o in outlets):
            if stop() or time.monotonic() >= deadline:
                return False
            time.sleep(0.05)
        return True

    def close(self) -> None:
        """Drop the outlets (their consumers see the streams end); safe to call twice."""
        # pylsl destroys an outlet with its last reference
        self._frames = self._markers = self._belief = None

    def __enter__(self) -> LslMirror:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
