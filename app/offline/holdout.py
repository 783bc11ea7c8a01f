"""Which episodes a model may be scored on: the split a model carries, the episodes it
trained or early-stopped on, and the holdout of an evaluation (never an episode the model
trained on)."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def load_split(path: Path):
    from reaction.split import Split

    return Split.load(path)  # SplitError / JSONFileError name the file


def _record_error(what: str, source: Any = None) -> ValueError:
    """A model whose recorded split cannot be read: scoring it would risk the episodes it
    trained on, so it is refused. The error names ``source`` (the model file) when known; else
    it is the error ``evaluate`` reports under the model file's name."""
    from app.bridges.evaluation import BaselineSplitError
    from reaction.split import SplitError

    what = f"the model's recorded split cannot be read: {what}"
    return SplitError(f"{source}: {what}") if source is not None else BaselineSplitError(what)


def _trained_episodes(meta: dict[str, Any]) -> dict[str, set[str]]:
    """participant -> the episodes the model's final training read (trained or early-stopped).
    The record's shape was checked when the model was loaded (``metadata_problem``)."""
    out: dict[str, set[str]] = {}
    parts = meta.get("split", {})
    for key in ("train", "test"):
        for row in parts.get(key, []):
            out.setdefault(row[0], set()).add(row[1])
    return out


def model_split(meta: dict[str, Any], source: Any = None):
    """The split a model was trained with (its ``split_file``, or for models made before split
    files existed, its recorded holdout and seed); None when it records none. A split file
    that is there but cannot be read is an error (see :func:`_record_error`), never None."""
    from reaction.split import Split, SplitError

    if meta.get("split_file") is not None:
        try:
            return Split.from_dict(meta["split_file"], "'split_file'")
        except SplitError as e:
            raise _record_error(str(e), source) from None
    holdout = meta.get("split", {}).get("holdout")
    if holdout is None:
        return None
    seed = meta.get("split_seed", 0)  # the seed of the first models' splits
    return Split(seed, dict(holdout), meta.get("dataset", {}).get("fingerprint"))


def _same_participants(meta: dict[str, Any], dataset: Any, participants: Any) -> set[str]:
    """The participants of ``dataset`` whose data is the model's own training data: the same
    participant fingerprint, or (for models that record only one) the same dataset's."""
    from reaction.split import dataset_fingerprints

    ds = meta.get("dataset", {})
    fingerprint, prints = dataset_fingerprints(dataset)
    trained_prints = ds.get("participant_fingerprints")
    if trained_prints is not None:
        return {p for p in participants if p in prints and trained_prints.get(p) == prints[p]}
    if ds.get("fingerprint") == fingerprint:
        return set(participants)
    return set()


def trained_episodes(model: Any, dataset: Any) -> set[tuple[str, str]]:
    """(participant, episode) of ``dataset`` that the model trained or early-stopped on:
    scoring them would flatter it."""
    meta = model.metadata if isinstance(model.metadata, dict) else {}
    pids = [p.id for p in dataset.participants]
    same = _same_participants(meta, dataset, pids)
    trained = _trained_episodes(meta)
    return {(p, e) for p, eps in trained.items() if p in same for e in eps}


def evaluation_holdout(model, dataset, data, split=None) -> tuple[dict[str, str], str]:
    """The episode to score for every participant of ``data``, and a phrase saying which.

    The holdout comes from ``split`` when given (a Split, or a split file's path), else from
    the split the model carries: a recorded entry is never recomputed. A participant the
    model's split lacks (one the model never saw) gets the split rule's episode. Refused
    (SplitError naming the dataset): any episode to score that the model trained on or
    early-stopped on - which is known for participants whose data is the model's own
    training data (same participant fingerprint, or the same dataset fingerprint)."""
    from reaction.split import Split, SplitError, holdout_episode
    from reaction.training import episodes_by_participant

    meta = model.metadata if isinstance(model.metadata, dict) else {}
    episodes = episodes_by_participant(data)
    recorded = model_split(meta)
    source = "the given split"
    if split is not None and not isinstance(split, Split):
        split, source = load_split(Path(split)), str(split)
    if split is not None:
        holdout = split.holdout_for(episodes, source)
        which = "holdout episodes of the given split"
    else:
        seed = recorded.seed if recorded else 0
        holdout, new = {}, []
        for pid in sorted(episodes):
            if recorded and pid in recorded.holdout and recorded.holdout[pid] in episodes[pid]:
                holdout[pid] = recorded.holdout[pid]
            else:
                holdout[pid] = holdout_episode(pid, episodes[pid], seed)
                new.append(pid)
        if recorded is None:
            which = f"one episode per participant by the split rule (seed {seed})"
        elif not new:
            which = "holdout episodes of the model's training split"
        else:
            which = (
                f"holdout episodes of the model's training split; {len(new)} participant(s)"
                f" it does not record by the split rule (seed {seed})"
            )
    same = _same_participants(meta, dataset, episodes)
    if same != set(episodes) and split is None and recorded is not None:
        which += "; participants whose data differs from the model's training data are new to it"
    trained = _trained_episodes(meta)
    leaks = sorted(f"{p}/{e}" for p, e in holdout.items() if p in same and e in trained.get(p, ()))
    if leaks:
        shown = ", ".join(leaks[:5]) + (" ..." if len(leaks) > 5 else "")
        raise SplitError(
            f"{dataset.root}: refusing to score {len(leaks)} episode(s) the model trained or"
            f" early-stopped on ({shown}): evaluate with the split the model was trained with"
        )
    return holdout, which
