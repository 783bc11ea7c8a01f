"""The studies' pace: how long a participant saw each step. The one home of these numbers.

From Zhang's 2021 thesis and the original study code (see the project's facts on Robotaxi):

- one step of the original game's GUI took about 0.75 s (a 19-frame move animation): the
  pace of the online study and of every live session here, and of ``robotaxi watch``/``play``;
- the stage-1 study replayed recorded episodes to its participants at about 0.79 s a step,
  and 1.17 s on a step with a pickup (its effect stayed on screen longer): the pace of
  ``collect`` and of the simulated stage-1 datasets' timelines.

Every one of them is a default: the step period is configurable wherever it is used.
"""

from __future__ import annotations

STUDY_STEP_PERIOD = 0.75
"""Seconds per step in the original game and the online study (thesis; original GUI)."""

STAGE1_STEP_PERIOD = 0.79
"""Seconds per step in the stage-1 replays of recorded episodes (thesis)."""

STAGE1_PICKUP_PERIOD = 1.17
"""Seconds a pickup step stayed on screen in the stage-1 replays (thesis)."""
