"""What the study adds to a live online session (``empathic online --store``, ``--lsl``): the
hooks :func:`app.live.session.run_online` calls, so that the live session never imports the
study."""

from __future__ import annotations

from typing import Any

from app.live.session import StudyHooks


def _lsl_mirror(session: str, *, time_scale: float) -> Any:
    from app.study.lsl import LslMirror  # pylsl: an optional extra, checked when asked for

    return LslMirror(session, time_scale=time_scale)


def session_hooks() -> StudyHooks:
    """The store and LSL hooks of a live session run for a study."""
    from app.study.replay import check_online_store, default_online_participant, finish_online_store

    return StudyHooks(
        default_participant=default_online_participant,
        check_store=check_online_store,
        finish_store=finish_online_store,
        lsl_mirror=_lsl_mirror,
    )
