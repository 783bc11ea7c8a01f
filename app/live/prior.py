"""The ``--prior`` option's value: ``uniform`` or a prior file, read into the belief's 6
probabilities. Used by the agent node, by ``empathic online`` before it starts one, and by
``empathic replay``."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from app.errors import CommandError
from belief import N_HYPOTHESES, PRIOR_KINDS, check_distribution, prior_probs
from reaction.jsonfile import read_json


def read_prior(text: str) -> np.ndarray:
    """``--prior``: ``uniform``, or a JSON file with 6 probabilities (``belief.HYPOTHESES``
    order) or ``{"kind": K, "p": P}`` (K one of belief.PRIOR_KINDS). Errors name the file."""
    if text == "uniform":
        return prior_probs("uniform")
    path = Path(text)
    data = read_json(path, "prior file")  # JSONFileError: "<file>: <what>"
    if isinstance(data, list):
        if len(data) != N_HYPOTHESES or not all(_is_number(x) for x in data):
            raise CommandError(path, f"a prior list must hold {N_HYPOTHESES} numbers")
        try:
            return check_distribution(data, N_HYPOTHESES, "the prior")
        except ValueError as e:
            raise CommandError(path, str(e)) from None
    if isinstance(data, dict):
        unknown = sorted(set(data) - {"kind", "p"})
        if unknown or "kind" not in data:
            raise CommandError(
                path, f'a prior object is {{"kind": K, "p": P}}; got keys {sorted(data)}'
            )
        kind, p = data["kind"], data.get("p")
        if not isinstance(kind, str) or kind not in PRIOR_KINDS:
            raise CommandError(path, f"prior kind {kind!r}: expected one of {list(PRIOR_KINDS)}")
        if p is not None and not _is_number(p):
            raise CommandError(path, f"prior mass p must be a number in [0, 1], got {p!r}")
        try:
            return prior_probs(kind, p)
        except ValueError as e:
            raise CommandError(path, str(e)) from None
    raise CommandError(
        path, f'expected a list of {N_HYPOTHESES} probabilities or {{"kind": K, "p": P}}'
    )


def _is_number(x: Any) -> bool:
    return not isinstance(x, bool) and isinstance(x, int | float) and math.isfinite(x)
