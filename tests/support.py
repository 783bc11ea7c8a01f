"""Helpers the tests share (imported as ``support``: pytest puts tests/ on the path): waiting
for a live condition, and a session store filled by simulation."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict
from typing import Any

from app.bridges.stage1 import SimulationConfig, simulation_draws
from app.study.payout import ROBOTAXI, episode_entries, start_entry
from reaction.simulator import ReactionModel
from reaction.timeline import REWARD_CLASSES
from robotaxi.rules import ACTION_NAMES


def wait_until(cond: Callable[[], object], timeout: float, what: str) -> None:
    """Poll ``cond`` every 50 ms until it is true; fail the test after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def simulate_into_store(store: Any, config: Any, model: Any = None) -> list[int]:
    """Fill ``store`` as collection sessions of simulated participants would, drawing exactly
    what ``app.bridges.stage1.simulate_dataset(config, model)`` draws: the same participants watch
    the same episodes with the same timelines and frames (annotations are not stored). Each
    participant gets one finished session with its ledger. Returns the session ids."""
    assert isinstance(config, SimulationConfig)
    draws = simulation_draws(config, model or ReactionModel())
    sessions = []
    for k, person in enumerate(draws.people):
        pid = person.pid
        store.add_participant(pid, consent_data=True, consent_video=False,
                              meta={"simulated": True, "seed": person.seed})  # fmt: skip
        sid = store.start_session(pid, "collect", {"simulated": asdict(config)})
        sessions.append(sid)
        store.ledger_append(
            pid, **_entry(start_entry(ROBOTAXI, f"sim/{sid}/start")), session_id=sid
        )
        for w in person.episodes:
            j, i, offset, timeline, session = (
                w.index,
                w.pool_index,
                w.clock_offset,
                w.timeline,
                w.session,
            )
            ep = draws.pool[i]
            eid = store.start_episode(
                sid, j + 1, name=f"pool_{i}", kind="mixed", seed=draws.pool_seeds[i],
                level=draws.level.name, skin="amber", source="simulated", clock_offset=offset,
            )  # fmt: skip
            store.add_offset(eid, offset, 0.0, None)
            store.add_frames(eid, session.frames)
            for n, (step, result) in enumerate(zip(timeline.steps, ep.steps, strict=True), 1):
                st = result.state
                state = {
                    "head": list(st.head),
                    "heading": st.heading.name,
                    "objects": [[c[0], c[1], o.key] for c, o in sorted(st.objects.items())],
                    "bounced": bool(result.bounced),
                }
                store.add_step(eid, n, step.t, ACTION_NAMES[result.action], step.reward,
                               step.object, state)  # fmt: skip
                if step.reward != 0:
                    label = REWARD_CLASSES.index(step.reward)
                    store.add_event(eid, n, step.t, step.object or "", step.reward, label)
            store.finish_episode(eid, steps=len(ep), earnings=float(ep.score))
            for e in episode_entries(ROBOTAXI, f"sim/{sid}/episode_{j + 1}",
                                     [s.reward for s in timeline.steps]):  # fmt: skip
                store.ledger_append(pid, **_entry(e), session_id=sid, episode_id=eid)
        store.add_survey(sid, {"age": 20 + k, "ai_familiarity": 1 + k % 5})
        store.finish_session(sid)
    return sessions


def _entry(e: Any) -> dict[str, Any]:
    return {"key": e.key, "kind": e.kind, "amount": e.amount, "note": e.note}
