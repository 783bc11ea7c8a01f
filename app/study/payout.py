"""The payout rules of stage-1 studies (thesis appendix A.1.3), as pure arithmetic.

A participant starts with ``start`` dollars in chips, pays ``lease`` per paid episode and wins
or loses each reward event's amount from ``rewards`` (by object name; a bare number is taken
as dollars: the game's rewards are the dollar amounts of the default table). The entries made
here go into the store's append-only ledger, whose keys make each payment happen once: an
episode's entries are keyed ``<episode_key>/lease`` and ``<episode_key>/earnings``.

Amounts are summed in whole cents, so a statement adds up exactly.
"""

from __future__ import annotations

import json
import math
import os
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from app.errors import CommandError

DEFAULT_REWARDS: dict[str, float] = {"passenger": 6.0, "road_block": -1.0, "parked_car": -5.0}


class PayoutError(ValueError):
    """A payout table that cannot be used: ``str`` is ``"<where>: <what>"``."""


def _cents(x: float) -> int:
    return round(x * 100)


@dataclass(frozen=True)
class LedgerEntry:
    """One line of the ledger before it is stored."""

    key: str
    kind: str  # "start", "lease", "earnings" (or "adjustment" for a hand correction)
    amount: float  # dollars, whole cents
    note: str


@dataclass(frozen=True)
class PayoutTable:
    """Dollars: the chips at the start, the lease per episode, the amount per reward event."""

    start: float = 12.0
    lease: float = 4.0
    rewards: Mapping[str, float] = field(default_factory=lambda: dict(DEFAULT_REWARDS))

    def __post_init__(self) -> None:
        problem = _table_problem(self.start, self.lease, self.rewards)
        if problem:
            raise PayoutError(f"payout table: {problem}")
        object.__setattr__(self, "start", float(self.start))
        object.__setattr__(self, "lease", float(self.lease))
        object.__setattr__(self, "rewards", {str(k): float(v) for k, v in self.rewards.items()})

    def amount(self, seen: float | str) -> float:
        """Dollars for one reward event: by object name, or a number taken as dollars."""
        if isinstance(seen, str):
            if seen not in self.rewards:
                raise PayoutError(f"payout table: no amount for {seen!r} (it has {self.names})")
            return float(self.rewards[seen])
        return float(seen)

    @property
    def names(self) -> str:
        return ", ".join(self.rewards) or "none"

    def to_dict(self) -> dict[str, Any]:
        return {"start": self.start, "lease": self.lease, "rewards": dict(self.rewards)}

    @classmethod
    def from_dict(cls, data: Any, where: str = "payout table") -> PayoutTable:
        """A Robotaxi table from its JSON form (``where`` names its file in errors): a key
        left out keeps its default - also inside ``rewards``, which are merged into the
        default amounts - and unknown keys or object names are refused."""
        if not isinstance(data, dict):
            raise PayoutError(f"{where}: must be a JSON object with start, lease and rewards")
        unknown = sorted(set(data) - {"start", "lease", "rewards"})
        if unknown:
            raise PayoutError(f"{where}: unknown key(s) {', '.join(unknown)}")
        d = cls()
        start, lease = data.get("start", d.start), data.get("lease", d.lease)
        given = data.get("rewards", DEFAULT_REWARDS)
        if not isinstance(given, Mapping) or not given:
            raise PayoutError(f"{where}: rewards must be a non-empty object of name: dollars")
        strange = sorted(str(k) for k in given if k not in DEFAULT_REWARDS)
        if strange:
            raise PayoutError(
                f"{where}: rewards: unknown object name(s) {', '.join(map(repr, strange))}"
                f" (the objects are {', '.join(DEFAULT_REWARDS)})"
            )
        rewards = {**DEFAULT_REWARDS, **given}
        problem = _table_problem(start, lease, rewards)
        if problem:
            raise PayoutError(f"{where}: {problem}")
        return cls(float(start), float(lease), rewards)


def _money_problem(x: Any, what: str) -> str | None:
    if isinstance(x, bool) or not isinstance(x, int | float):
        return f"{what} must be a number of dollars, got {x!r}"
    if not math.isfinite(x) or abs(x) > 1e6:
        return f"{what} must be a finite amount within a million dollars, got {x!r}"
    if abs(x * 100 - round(x * 100)) > 1e-6:
        return f"{what} {x!r} is not a whole number of cents"
    return None


def _table_problem(start: Any, lease: Any, rewards: Any) -> str | None:
    for value, what in ((start, "start"), (lease, "lease")):
        problem = _money_problem(value, what)
        if problem:
            return problem
    if lease < 0 or start < 0:
        return "start and lease must be >= 0 (the lease is paid, never received)"
    if not isinstance(rewards, Mapping) or not rewards:
        return "rewards must be a non-empty object of name: dollars"
    for name, value in rewards.items():
        if not isinstance(name, str) or not name:
            return f"reward name {name!r} is not a non-empty string"
        problem = _money_problem(value, f"rewards.{name}")
        if problem:
            return problem
    return None


def parse_table(text: str, where: str) -> PayoutTable:
    """A table from the text of a JSON file (``where`` names it in errors)."""
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise PayoutError(f"{where}: not JSON ({e.msg}, line {e.lineno})") from None
    return PayoutTable.from_dict(data, where)


ROBOTAXI = PayoutTable()
"""The stage-1 Robotaxi studies: $12 to start, $4 lease, +6 / -1 / -5."""
SORTING = PayoutTable(start=0.0, lease=0.0, rewards={"recycled": 2, "wrong_bin": -1, "nothing": 0})
"""The robotic sorting task (thesis 5.3): +2 for an item recycled right, -1 for a wrong bin."""


def start_entry(table: PayoutTable, key: str) -> LedgerEntry:
    """The chips on the table before the first episode."""
    return LedgerEntry(key, "start", table.start, "starting chips")


def episode_entries(
    table: PayoutTable, episode_key: str, rewards_seen: Sequence[float | str], label: str = ""
) -> list[LedgerEntry]:
    """A paid episode's two entries: the lease (``-lease``), then the earnings - the sum of
    its reward events (zeros are steps without one), grouped by amount in the note."""
    name = label or episode_key.rsplit("/", 1)[-1]  # "collect/3/episode_2" -> "episode_2"
    counts: Counter[int] = Counter()
    for seen in rewards_seen:
        c = _cents(table.amount(seen))
        if c:
            counts[c] += 1
    earned = sum(c * n for c, n in counts.items())
    detail = ", ".join(f"{n} x {c / 100:+g}" for c, n in sorted(counts.items(), reverse=True))
    return [
        LedgerEntry(f"{episode_key}/lease", "lease", -table.lease, f"{name}: vehicle lease"),
        LedgerEntry(
            f"{episode_key}/earnings",
            "earnings",
            earned / 100,
            f"{name}: earnings" + (f" ({detail})" if detail else " (no reward events)"),
        ),
    ]


def _field(entry: LedgerEntry | Mapping[str, Any], name: str) -> Any:
    return entry[name] if isinstance(entry, Mapping) else getattr(entry, name)


def total(entries: Sequence[LedgerEntry | Mapping[str, Any]]) -> float:
    """The sum of the entries' amounts (exact, in cents)."""
    return sum(_cents(float(_field(e, "amount"))) for e in entries) / 100


def statement(entries: Sequence[LedgerEntry | Mapping[str, Any]]) -> list[str]:
    """The statement line by line: each entry with its amount and the balance after it, then
    the total. ``entries`` are LedgerEntries or the store's ledger rows."""
    lines, balance = [], 0
    for e in entries:
        cents = _cents(float(_field(e, "amount")))
        balance += cents
        lines.append(f"{_field(e, 'note'):<52} {cents / 100:+9.2f}   balance {balance / 100:9.2f}")
    lines.append(f"{'total':<52} {balance / 100:9.2f}")
    return lines


def read_payout_table(path: str | os.PathLike[str]) -> PayoutTable:
    """The payout table in the JSON file ``path`` (``--payout FILE``), or CommandError."""
    p = Path(path)
    if p.is_dir():
        raise CommandError(p, "is a folder, not a payout table (a JSON file)")
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CommandError(p, "no such payout table") from None
    except UnicodeDecodeError:
        raise CommandError(p, "not a payout table (not UTF-8 text)") from None
    return parse_table(text, str(p))
