"""The ablations of ``empathic evaluate --ablations``: the model retrained, on its own dataset
and split and with its recorded settings, without the auxiliary task, on FAU only and on head
motion only, each scored on the same holdout."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from app.errors import CommandError
from app.offline.training import train_model

ABLATION_KEYS = ("max_epochs", "patience", "epoch_windows", "anchors", "seed", "device")


def ablation_plan(
    model: Any, model_file: Path, dataset: Path, holdout: dict[str, str]
) -> dict[str, Any]:
    """What the ablations retrain with, read from the model's training record and checked
    before any work: its settings and hyper-parameters (errors name the model file) and its
    split, which must be the one evaluated here."""
    from app.offline.holdout import model_split
    from reaction.search import check_params
    from reaction.training import TrainConfig

    meta = model.metadata
    config = meta.get("train_config")
    if not isinstance(config, dict) or not all(k in config for k in ABLATION_KEYS):
        raise CommandError(
            model_file, "no training record: ablations retrain a model made by 'empathic train'"
        )
    overrides = {k: config[k] for k in ABLATION_KEYS}
    params = meta.get("params", {})
    try:
        TrainConfig(**overrides)
    except (TypeError, ValueError) as e:
        raise CommandError(model_file, f"its recorded 'train_config' cannot be used: {e}") from None
    try:
        params = check_params(params)
    except ValueError as e:
        raise CommandError(model_file, f"its recorded 'params' cannot be used: {e}") from None
    split = model_split(meta)
    if split is None or any(split.holdout.get(p) != e for p, e in holdout.items()):
        raise CommandError(
            dataset,
            "ablations retrain on the model's own training dataset and split: evaluate it on"
            " that dataset",
        )
    return {"model": model_file, "overrides": overrides, "params": params, "split": split}


def run_ablations(
    dataset: Path, plan: dict[str, Any], holdout: dict[str, str], seed: int, into: dict[str, Any]
) -> dict[str, list]:
    """Retrain without the auxiliary task, on FAU only and on head motion only (with the
    settings of :func:`ablation_plan`); their summaries go into ``into``, their tau curves
    are returned."""
    from app.bridges.evaluation import evaluate_holdout
    from app.plots import early_stopping_ce

    variants = {
        "no aux": {"no_aux": True},
        "FAU only": {"embed_head": 0},
        "head only": {"embed_fau": 0},
    }
    curves = {}
    for name, change in variants.items():
        params = {**plan["params"], **{k: v for k, v in change.items() if k != "no_aux"}}
        print(f"ablation: {name}")
        try:
            variant, vdata = train_model(
                dataset,
                params,
                dict(plan["overrides"]),
                no_aux=change.get("no_aux", False),
                split=plan["split"],
            )
        except CommandError as e:
            if e.where not in ("options", "hyper-parameters"):
                raise
            # those are the model's recorded settings, not options of this command
            raise CommandError(plan["model"], f"its recorded training settings: {e.what}") from None
        r = evaluate_holdout(variant, vdata, holdout, seed=seed)
        into[name] = {
            "summary": r["model"],
            "after_events": r["after_events"],
            "excluded": r["excluded"],
            "taus": {p: v["tau"] for p, v in r["participants"].items()},
            "best_early_stopping_ce": min(
                early_stopping_ce(h) for h in variant.metadata["history"]
            ),
        }
        curves[name] = r["curves"]
    return curves
