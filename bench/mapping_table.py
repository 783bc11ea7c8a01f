"""Does the mapping earn its place? Run: python bench/mapping_table.py --work DIR [--quick]

For each population (``default`` and ``second``, see docs/dataset.md) a 17 x 3 dataset is
simulated (``--seed``), its split drawn once, and the mapping trained with ``--runs`` seeds on
the same early-stopping split (``reaction.training.train_runs``, as ``empathic train --runs N
--ensemble --calibrate``). On each population's holdout, and on the other population's
holdout (the cross-population case: new people react differently), it prints, side by side on
exactly the same events and with the same belief update:

- random: the random ranking (the mean of 1000 draws per participant);
- logistic: the pooled logistic regression of ``evaluate --baselines``, trained on exactly the
  mapping's training parts, C chosen on its early-stopping parts;
- mapping: each run alone (mean +- sd over runs);
- ensemble: the mean of the runs' probabilities, raw and temperature-scaled (T fitted on the
  early-stopping split's events, never the holdout);
- ideal observer (simulated data only): sees the hidden reactions, the ceiling.

Columns: mean holdout tau, one-sided Wilcoxon p (> 0), the paired Wilcoxon p of reader -
logistic (> 0), 3-class balanced accuracy, cross-entropy and top-label ECE per event. A recipe
(``--recipe NAME``, see RECIPES) changes the training settings; the recipe to ship is chosen on
the early-stopping cross-entropy, which the table prints too, never on the holdout columns.
``--markdown`` prints the tables for docs/mapping.md. Trained models are kept in --work (a
second run with the same settings reuses them). ``--quick``: 2 x 3 datasets, 2 runs of 2 short
epochs, in a temporary folder unless --work is given: a smoke test whose figures mean little.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from app.bridges.evaluation import (
    compare_baselines,
    fit_logistic,
    holdout_predictions,
    ideal_observer_predictions,
    logistic_parts,
    random_ranking_tau,
    wilcoxon_greater,
)
from app.bridges.stage1 import SimulationConfig, simulate_dataset
from reaction.dataset import Dataset
from reaction.features import FeatureConfig
from reaction.mapping import MappingModel
from reaction.simulator import load_population
from reaction.split import split_for_dataset
from reaction.training import (
    TrainConfig,
    episodes_by_participant,
    load_episodes,
    mapping_for,
    train_runs,
)

# the machine line every table carries (bench/ is scripts, not a package)
sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine_line

RECIPES: dict[str, dict] = {
    # the thesis's configuration as `empathic train` runs it (the shipped default's recipe)
    "thesis": {},
    # the original code's schedule: many more epochs before giving up
    "long": {"train": {"max_epochs": 100, "patience": 15}},
    # one window per event, at its onset, instead of every pooled frame of its step
    "onset": {"train": {"anchors": "onset"}},
    # less dropout (0.3 instead of the thesis's 0.63)
    "light": {"mapping": {"dropout": 0.3}},
}


def load(root: Path):
    dataset = Dataset.open(root)
    return dataset, load_episodes(dataset, FeatureConfig())


# --quick: the smallest data the split takes, and training cut short (names kept apart in --work)
QUICK_SIMULATION = {"participants": 2, "episodes": 3, "pool": 3}
QUICK_TRAIN = {"max_epochs": 2, "epoch_windows": 300}


def ensure_dataset(work: Path, population: str, seed: int, quick: bool = False) -> Path:
    root = work / f"data_{population}_{seed}{'_quick' if quick else ''}"
    if not (root / "dataset.json").exists():
        model, info = load_population(population)
        config = SimulationConfig(seed=seed, **(QUICK_SIMULATION if quick else {}))
        simulate_dataset(root, config, model, progress=True, population=info)
    return root


def train(
    work: Path, name: str, data, holdout, runs: int, recipe: str, quick: bool = False
) -> MappingModel:
    path = work / f"{name}_{recipe}_x{runs}{'_quick' if quick else ''}.pt"
    if path.exists():
        return MappingModel.load(path)
    features = FeatureConfig()
    settings = RECIPES[recipe]
    mapping = mapping_for(features, data, **settings.get("mapping", {}))
    config = replace(TrainConfig(device="cpu"), **settings.get("train", {}))
    if quick:
        config = replace(config, **QUICK_TRAIN)
    result = train_runs(
        data, features, mapping, config, holdout, runs=runs, ensemble=True,
        calibrate_temperature=True,
        progress=lambda run, epoch: print(f"\r  {name} {recipe}: run {run + 1}/{runs}, epoch"
                                          f" {epoch}", end="", file=sys.stderr),
    )  # fmt: skip
    print(file=sys.stderr)
    model = result.model
    model.metadata.update(split=result.split, runs=result.runs, calibration=result.calibration)
    model.save(path)
    return model


def readers_for(model: MappingModel, train_data, dataset, data, holdout) -> dict:
    """Every reader's predictions for ``data``'s holdout; the logistic trains on
    ``train_data`` (the mapping's own training data) with the mapping's parts."""
    # the parts the model records, read as evaluate --baselines reads them
    own_holdout = model.metadata["split"]["holdout"]
    train_parts, test_parts, _ = logistic_parts(model.metadata, train_data, own_holdout)
    members = [MappingModel(m, model.features, {}) for m in model.members]
    raw = None
    if len(model.members) > 1:
        raw = MappingModel.ensemble(model.members, model.features, {}, 1.0)
    readers = {f"ensemble (T = {model.temperature:.2f})": model}
    if raw is not None:
        readers["ensemble (raw)"] = raw
    for i, m in enumerate(members):
        readers[f"run {i}"] = m
    readers["logistic"] = fit_logistic(model, train_data, train_parts, test_parts)
    preds = {name: holdout_predictions(r, data, holdout) for name, r in readers.items()}
    ideal, why = ideal_observer_predictions(dataset, data, holdout, preds["logistic"])
    if ideal is not None:
        preds["ideal observer"] = ideal
    else:
        print(f"  ideal observer left out: {why}", file=sys.stderr)
    return preds


def table(preds: dict, seed: int = 0) -> dict:
    reference = next(iter(preds.values()))
    participants = [p for p in sorted(reference) if len(reference[p].objects) > 0]
    rng = np.random.default_rng([seed, 0xBA5E])
    random_taus = {p: random_ranking_tau(reference[p].truth, rng, 1000) for p in participants}
    mapped = {"mapping" if i == 0 else k: v for i, (k, v) in enumerate(preds.items())}
    out = compare_baselines(mapped, random_taus, participants)
    first = next(iter(preds))
    out[first] = out.pop("mapping")
    for name, row in out.items():
        if name in ("random", "mapping_vs_logistic") or "taus" not in row:
            continue
        diff = [row["taus"][p] - out["logistic"]["taus"][p] for p in participants]
        row["vs_logistic_p"] = wilcoxon_greater(diff) if name != "logistic" else None
    runs = [out[k] for k in out if k.startswith("run ")]
    if runs:
        keys = ("mean_tau", "wilcoxon_p", "vs_logistic_p", "balanced_accuracy", "cross_entropy")
        out["mapping (runs)"] = {
            **{k: float(np.mean([r[k] for r in runs])) for k in (*keys, "ece")},
            **{f"{k}_sd": float(np.std([r[k] for r in runs], ddof=1)) for k in (*keys, "ece")},
        }
    return out


ORDER = ("random", "logistic", "mapping (runs)", "ensemble (raw)", "ensemble (T", "ideal")


def print_table(title: str, out: dict, markdown: bool) -> None:
    rows = []
    for prefix in ORDER:
        rows += [k for k in out if k.startswith(prefix)]
    print(f"\n{machine_line()}")
    print(title)
    head = ("reader", "mean tau", "p (> 0)", "p (> logistic)", "bal. acc.", "CE", "ECE")
    if markdown:
        print("| " + " | ".join(head) + " |")
        print("|" + "---|" * len(head))
    else:
        print(f"{head[0]:<22}" + "".join(f"{h:>15}" for h in head[1:]))
    for name in rows:
        r = out[name]

        def cell(key: str, fmt: str, r=r) -> str:
            v = r.get(key)
            if v is None:
                return "-"
            sd = r.get(f"{key}_sd")
            return format(v, fmt) + ("" if sd is None else " ± " + format(sd, fmt))

        cells = [
            cell("mean_tau", ".3f"),
            cell("wilcoxon_p", ".2g"),
            cell("vs_logistic_p", ".2g"),
            cell("balanced_accuracy", ".3f"),
            cell("cross_entropy", ".3f"),
            cell("ece", ".3f"),
        ]
        if markdown:
            print(f"| {name} | " + " | ".join(cells) + " |")
        else:
            print(f"{name:<22}" + "".join(f"{c:>15}" for c in cells))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--work", type=Path, help="datasets and models go here (required)")
    parser.add_argument("--seed", type=int, default=2026, help="dataset seed (default 2026)")
    parser.add_argument("--runs", type=int, default=4, help="training seeds (default 4)")
    parser.add_argument("--recipe", choices=sorted(RECIPES), default="thesis")
    parser.add_argument("--populations", default="default,second")
    parser.add_argument("--markdown", action="store_true")
    parser.add_argument("--quick", action="store_true", help="tiny and short: a smoke test")
    args = parser.parse_args()
    if args.quick:
        args.runs = 2
        if args.work is None:
            with tempfile.TemporaryDirectory(prefix="bench-mapping-") as tmp:
                args.work = Path(tmp)
                return run(args)
    if args.work is None:
        parser.error("--work DIR is required (without --quick)")
    return run(args)


def run(args: argparse.Namespace) -> int:
    args.work.mkdir(parents=True, exist_ok=True)
    pops = args.populations.split(",")
    loaded, models = {}, {}
    for pop in pops:
        root = ensure_dataset(args.work, pop, args.seed, args.quick)
        dataset, data = load(root)
        split = split_for_dataset(dataset, episodes_by_participant(data), 0)
        loaded[pop] = (dataset, data, split.holdout_for(episodes_by_participant(data)))
        models[pop] = train(
            args.work, pop, data, loaded[pop][2], args.runs, args.recipe, args.quick
        )
        runs = models[pop].metadata["runs"]
        print(
            f"{pop}: early-stopping CE per run {runs['best_test_ce_mean']:.4f}"
            f" ± {runs['best_test_ce_sd'] or 0:.4f}, ensemble {runs.get('ensemble_test_ce')},"
            f" T = {models[pop].temperature:.3f}"
        )
    results = {}
    for trained in pops:
        for scored in pops:
            dataset, data, holdout = loaded[scored]
            preds = readers_for(models[trained], loaded[trained][1], dataset, data, holdout)
            out = table(preds)
            results[f"{trained}->{scored}"] = out
            title = (
                f"recipe {args.recipe}: trained on population {trained}, holdout of {scored}"
                f" ({out['logistic']['events']} events, {out['logistic']['n']} participants)"
            )
            print_table(title, out, args.markdown)
    slim = {
        k: {n: {m: v for m, v in r.items() if m not in ("taus", "curves")} for n, r in t.items()}
        for k, t in results.items()
    }
    name = f"table_{args.recipe}{'_quick' if args.quick else ''}.json"
    (args.work / name).write_text(json.dumps(slim, indent=2, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
