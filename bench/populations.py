"""The packaged populations of simulated participants, side by side.

Run: python bench/populations.py [--participants 100] [--quick]

Participants (seeds 1000 on) each watch one of 6 behaviour-agent episodes (the stage-1 timing);
for each population the table gives the share of events with a visible reaction per reward
class and in all, the share of reactions to -5 and -1 that look positive (amusement), how many
participants are amused by crashes and how many barely react, the median onset of a reaction
after its event and its median duration, the share of frames with the face lost, and the
ideal observer's recall per class (it sees every latent reaction: the ceiling of any reader;
its defaults, 200 participants x 50 events per class). docs/dataset.md quotes the table.
``--quick``: 10 participants and a small ideal observer: a smoke test whose figures mean little.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from app.bridges.timelines import episode_timeline
from reaction.simulator import SimulatedParticipant, ideal_observer, load_population
from robotaxi.agents import MixedAgent
from robotaxi.env import RobotaxiEnv
from robotaxi.episode import rollout

# the machine line every table carries (bench/ is scripts, not a package)
sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine_line


def describe(name: str, participants: int, observer: dict) -> dict[str, str]:
    model, _ = load_population(name)
    env = RobotaxiEnv()
    timelines = [
        episode_timeline(rollout(env, MixedAgent(env.level), seed=k), clock_offset=1.0)
        for k in range(6)
    ]
    reacted, events = np.zeros(3), np.zeros(3)
    amused_neg = neg = 0
    amused_people = barely = 0
    onsets, durations, lost, frames = [], [], 0, 0
    for k in range(participants):
        person = SimulatedParticipant(model, seed=1000 + k)
        amused_people += person.params.amused
        barely += person.params.barely_reacts
        tl = timelines[k % len(timelines)]
        labels = [e.label for e in tl.events()]
        session = person.watch(tl, seed=k)
        by_event = {r.event: r for r in session.reactions if r.cause == "event"}
        for i, label in enumerate(labels):
            events[label] += 1
            r = by_event.get(i)
            if r is None:
                continue
            reacted[label] += 1
            onsets.append(r.onset - tl.events()[i].t)
            durations.append(r.duration)
            if label < 2:
                neg += 1
                amused_neg += r.sentiment == "positive"
        lost += int((~session.frames.success).sum())
        frames += len(session.frames)
    rates = reacted / events
    recall = [observer[f"recall_{c}"] for c in ("-5", "-1", "+6")]
    return {
        "events with a visible reaction, -5 / -1 / +6": " / ".join(f"{r:.2f}" for r in rates),
        "all events with a visible reaction": f"{reacted.sum() / events.sum():.2f}",
        "reactions to -5 and -1 that look positive (amusement)": f"{amused_neg / max(neg, 1):.2f}",
        "amused participants / barely reacting ones": (
            f"{amused_people} / {barely} of {participants}"
        ),
        "median onset after the event / median duration": (
            f"{np.median(onsets):.2f} s / {np.median(durations):.2f} s"
        ),
        "frames with the face lost": f"{100 * lost / frames:.1f}%",
        "ideal observer recall -5 / -1 / +6 (balanced)": (
            " / ".join(f"{r:.2f}" for r in recall) + f" ({observer['balanced_accuracy']:.2f})"
        ),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--participants", type=int, default=100)
    parser.add_argument("--populations", default="default,second")
    parser.add_argument("--quick", action="store_true", help="10 participants: a smoke test")
    args = parser.parse_args()
    names = [n for n in args.populations.split(",") if n]
    observer_size = {"participants": 20, "events_per_class": 10} if args.quick else {}
    if args.quick:
        args.participants = 10
    columns = {}
    for name in names:
        observer = ideal_observer(load_population(name)[0], **observer_size)
        columns[name] = describe(name, args.participants, observer)
    print(machine_line())
    print(f"| | {' | '.join(names)} |")
    print("|---|" + "---|" * len(names))
    for row in columns[names[0]]:
        print(f"| {row} | {' | '.join(columns[n][row] for n in names)} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
