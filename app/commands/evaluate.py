"""``empathic evaluate | evaluate-priors``: how well a reaction mapping ranks the rewards."""

from __future__ import annotations

import argparse
import json
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from app.argtypes import SEED, float_in, int_in
from app.errors import CommandError
from app.offline.ablations import ablation_plan, run_ablations
from app.offline.holdout import evaluation_holdout
from app.offline.training import load_dataset
from app.outputs import check_output_dir, write_bytes, write_text

EVALUATE_FILES = (
    "report.json",
    "tau_per_participant.png",
    "tau_vs_events.png",
    "loss_profile.png",
    "reliability.png",
)
PRIORS_FILES = ("priors.json", "prior_recovery.png")
MODEL_HELP = "a model file, or 'default' for the packaged mapping"
# The thesis repeats 100 times; 100x that takes seconds and a few MB; 10^9 asked for 128 GB.
MAX_REPETITIONS = 10_000
# The thesis's soft truth uses lambda = 3; at 100 the soft truth already puts all but 1e-28 of
# its mass on the truth, and beyond ~1100 the other rankings' weights underflow to 0. A
# negative lambda would make the worst ranking the "truth".
LAMBDA_RANGE = (0.0, 100.0)


def register(commands: argparse._SubParsersAction) -> None:
    ev = commands.add_parser(
        "evaluate", help="holdout Kendall tau of a mapping's rankings, with plots",
        description="For each participant, the mapping's predictions for the reward events of"
                    " their holdout episode update a uniform belief over the 6 rankings; the"
                    " Kendall tau of the MAP ranking is reported after every event (plotted),"
                    " after 5, 10, 25, 50 and all events, with a one-sided Wilcoxon"
                    " signed-rank test against 0 and a uniformly random ranking as baseline"
                    " (its tau averaged over 1000 draws per participant). Calibration of the"
                    " per-event probabilities over the holdout events: balanced accuracy,"
                    " cross-entropy, expected calibration error (ECE) and a reliability plot;"
                    " for a model with a temperature, the raw (T = 1) probabilities beside the"
                    " scaled ones, with the belief's tau and KL from the soft truth after 5, 10"
                    " and 25 events for each. --baselines scores, on the same events with the"
                    " same belief update, a logistic regression on pooled window features"
                    " trained on the model's own training parts, and for a simulated dataset"
                    " the ideal observer that sees every latent reaction (the ceiling)."
                    " Participants without a usable event are reported and left out. Writes"
                    " OUT/report.json and PNG plots (existing ones only with --force).",
    )  # fmt: skip
    _inputs_and_outputs(ev, "_evaluation")
    ev.add_argument(
        "--ablations",
        action="store_true",
        help="also train and evaluate: no auxiliary task, FAU only, head only",
    )
    ev.add_argument(
        "--baselines",
        action="store_true",
        help="also score a logistic regression on pooled window features (trained on the"
        " model's training parts, C chosen on its early-stopping parts), the random ranking"
        " and, for a simulated dataset, the ideal observer, side by side with the mapping",
    )
    ev.add_argument(
        "--seed", type=SEED, default=0, help="seed of the random baseline and the logistic's"
    )
    ev.set_defaults(run=_evaluate)

    pri = commands.add_parser(
        "evaluate-priors", help="the thesis's prior-recovery experiment (5.1.4)",
        description="Start the belief from 7 priors (uniform; the worst, best or second-best"
                    " ranking with mass 0.5 or 0.9) and update it with the mapping's holdout"
                    " predictions drawn without replacement; tau of the MAP ranking and"
                    " KL(soft truth || belief) after n events, averaged over repetitions.",
    )  # fmt: skip
    _inputs_and_outputs(pri, "_priors")
    pri.add_argument(
        "--repetitions",
        type=int_in(1, MAX_REPETITIONS),
        default=100,
        help="random event orders per prior (default 100, the thesis's;"
        f" at most {MAX_REPETITIONS})",
    )
    pri.add_argument(
        "--lambda",
        dest="lam",
        type=float_in(*LAMBDA_RANGE),
        default=3.0,
        help="sharpness of the soft true belief exp(lambda * tau)/Z (default 3, the thesis's;"
        f" {LAMBDA_RANGE[0]:g} to {LAMBDA_RANGE[1]:g})",
    )
    pri.add_argument("--seed", type=SEED, default=0)
    pri.set_defaults(run=_priors)


def _inputs_and_outputs(p: argparse.ArgumentParser, out_suffix: str) -> None:
    """MODEL, DATASET, --out, --force and --split: what both commands read and write."""
    p.add_argument("model", type=Path, metavar="MODEL", help=MODEL_HELP)
    p.add_argument("dataset", type=Path, metavar="DATASET")
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help=f"report folder (default: MODEL without suffix + '{out_suffix}')",
    )
    p.add_argument("--force", action="store_true", help="replace existing report files")
    p.add_argument(
        "--split",
        type=Path,
        default=None,
        metavar="SPLIT.json",
        help="score the holdout episodes of this split file (default: the split the model"
        " records; participants it lacks get the split rule's episode)",
    )


def _load(args: argparse.Namespace, files: tuple[str, ...], suffix: str):
    """Check the output folder, then load the model (and check what the command reads from
    its metadata), the dataset and its holdout."""
    from app.plots import history_problem
    from reaction.mapping import default_model_path, is_default_name, load_model

    default = is_default_name(args.model)
    model_file = default_model_path() if default else args.model
    if args.out is not None:
        out = args.out
    elif default:
        out = Path("default" + suffix)  # in the working folder, never inside the package
    else:
        out = args.model.with_name(args.model.stem + suffix)
    inputs = [model_file, args.dataset, args.split]
    check_output_dir(out, files, inputs=inputs, force=args.force)
    model = load_model(args.model)
    history = model.metadata.get("history")
    if "loss_profile.png" in files and history:
        # MappingModel.load checked the types; the plot needs every loss of every epoch
        bad = history_problem(history)
        if bad:
            raise CommandError(args.model, f"{bad}: cannot draw its loss profile")
    dataset, data = load_dataset(args.dataset, model.features)
    holdout, which = evaluation_holdout(model, dataset, data, args.split)
    return out, model, dataset, data, holdout, which


@contextmanager
def _evaluation_errors(model: Path, dataset: Path) -> Iterator[None]:
    """Name the file a library error is about (their messages do not)."""
    from app.bridges.evaluation import BaselineSplitError, EvaluationError
    from reaction.mapping import FeatureMismatchError

    try:
        yield
    except BaselineSplitError as e:
        raise CommandError(model, str(e)) from None
    except FeatureMismatchError as e:
        raise CommandError(model, f"{e} (the model cannot read these features)") from None
    except EvaluationError as e:
        raise CommandError(dataset, str(e)) from None


def _evaluate(args: argparse.Namespace) -> int:
    from app import plots
    from app.bridges.evaluation import (
        calibration_report,
        evaluate_predictions,
        holdout_predictions,
        logistic_parts,
        model_temperature,
        p_note,
        verdict,
    )

    with _evaluation_errors(args.model, args.dataset):
        out, model, dataset, data, holdout, which = _load(args, EVALUATE_FILES, "_evaluation")
        # the logistic's parts and the ablations' settings are checked before any work
        parts = logistic_parts(model.metadata, data, holdout) if args.baselines else None
        plan = ablation_plan(model, args.model, args.dataset, holdout) if args.ablations else None
        preds = holdout_predictions(model, data, holdout)
        report = evaluate_predictions(preds, holdout, seed=args.seed)
    report.update(
        model=str(args.model),
        dataset=str(args.dataset),
        evaluated_on=which,
        trained_on=model.metadata.get("trained_on"),
        summary=report.pop("model"),
    )
    curves = {"mapping": report.pop("curves")}
    scored = {p: r for p, r in report["participants"].items() if p not in report["excluded"]}
    with _evaluation_errors(args.model, args.dataset):
        report["calibration"] = calibration_report(preds, list(scored), model_temperature(model))
        if args.baselines:
            report["baselines"] = _baselines(
                args, model, dataset, data, holdout, preds, scored, parts
            )
            for name, b in report["baselines"].items():
                if name not in ("mapping", "random") and "curves" in b:
                    curves[name] = b.pop("curves")
            report["baselines"]["mapping"].pop("curves", None)
    if args.ablations:
        report["ablations"] = {}
        with _evaluation_errors(args.model, args.dataset):
            curves.update(
                run_ablations(args.dataset, plan, holdout, args.seed, report["ablations"])
            )
    taus = {p: r["tau"] for p, r in scored.items()}
    rand = {p: r["random_tau"] for p, r in scored.items()}
    s, b = report["summary"], report["random_baseline"]
    floor = f"; at least {s['smallest_p']:.2g} with n = {s['n_nonzero']}" if p_note(s) else ""
    # every figure is rendered before the first file is written: a failure leaves no part
    # of a report (nor a new report beside an old run's plots)
    figures = {
        "tau_per_participant.png": plots.sorted_tau_chart_figure(
            taus,
            baseline=rand,
            baseline_label=f"random ranking (mean of {report['random_draws']} draws)",
            title=f"holdout tau per participant (mean {s['mean_tau']:.3f},"
            f" Wilcoxon p = {s['wilcoxon_p']:.2g}{floor})",
            excluded=list(report["excluded"]),
        ),
        "tau_vs_events.png": plots.tau_vs_events_figure(curves, report["random_expected_tau"]),
    }
    if model.metadata.get("history"):
        figures["loss_profile.png"] = plots.loss_profile_figure(
            model.metadata["history"], model.metadata.get("best_epoch", 0)
        )
    figures["reliability.png"] = plots.reliability_figure(report["calibration"])
    pngs = {name: plots.png_bytes(fig) for name, fig in figures.items()}
    report["verdict"] = (
        f"mean holdout tau {s['mean_tau']:.3f} over {s['n']} participants, {verdict(s)};"
        f" random ranking: mean tau {b['mean_tau']:.3f} (p = {b['wilcoxon_p']:.3g})"
    )
    text = _report_json(report, args.model)
    for name, data in pngs.items():
        write_bytes(out / name, data)
    write_text(out / "report.json", text)

    print(f"{args.model} on {args.dataset} ({which}); trained on {report['trained_on']}")
    print(f"  {'participant':<12} {'events':>6} {'tau':>7} {'random':>7}  MAP ranking")
    for pid, r in scored.items():
        print(f"  {pid:<12} {r['events']:>6} {r['tau']:>7.3f} {r['random_tau']:>7.3f}  {r['map']}")
    for pid, why in report["excluded"].items():
        print(f"  {pid:<12} left out: {why}")
    print(
        "  after n events: "
        + ", ".join(f"{n}: {v['mean_tau']:.3f}" for n, v in report["after_events"].items())
    )
    _print_calibration(report["calibration"])
    if "baselines" in report:
        _print_baselines(report["baselines"], report["random_draws"])
    for name, a in report.get("ablations", {}).items():
        print(
            f"  ablation {name:<10} mean tau {a['summary']['mean_tau']:.3f}"
            f" (p = {a['summary']['wilcoxon_p']:.3g}), best early-stopping cross-entropy"
            f" {a['best_early_stopping_ce']:.4f}"
        )
    print(report["verdict"])
    print(f"report and plots in {out}")
    return 0


def _baselines(args, model, dataset, data, holdout, preds, scored, parts) -> dict[str, Any]:
    """The logistic regression, the random ranking and (simulated data) the ideal observer,
    on the mapping's holdout events; see :func:`app.bridges.evaluation.compare_baselines`."""
    from app.bridges.evaluation import (
        compare_baselines,
        fit_logistic,
        holdout_predictions,
        ideal_observer_predictions,
    )
    from reaction.baselines import LogisticConfig

    meta = model.metadata if isinstance(model.metadata, dict) else {}
    train, select, source = parts
    recorded = meta.get("dataset") if isinstance(meta.get("dataset"), dict) else {}
    same_data = recorded.get("fingerprint") == dataset.fingerprint()
    print(
        f"baselines: logistic regression on {len(train)} training parts ({source}"
        + ("" if same_data else "; the mapping trained on another dataset, these are the"
           " episodes of the same names here") + ")"
    )  # fmt: skip
    logistic = fit_logistic(model, data, train, select, LogisticConfig(seed=args.seed))
    readers = {"mapping": preds, "logistic": holdout_predictions(logistic, data, holdout)}
    ideal, ideal_note = ideal_observer_predictions(dataset, data, holdout, preds)
    if ideal is not None:
        readers["ideal observer"] = ideal
    random_taus = {p: r["random_tau"] for p, r in scored.items()}
    out = compare_baselines(readers, random_taus, list(scored))
    out["logistic"]["model"] = logistic.describe()
    out["logistic"]["training"] = {
        "source": source,
        "same_data_as_mapping": same_data,
        "train": [[*q.key, q.half] for q in train],
        "select": [[*q.key, q.half] for q in select],
    }
    if ideal is None:
        out["ideal observer"] = {"skipped": ideal_note}
    else:
        out["ideal observer"]["source"] = ideal_note
    return out


def _report_json(report: dict[str, Any], model: Path) -> str:
    """The report as strict JSON: a NaN or infinity in it is a bug upstream, never written."""
    try:
        return json.dumps(report, indent=2, allow_nan=False) + "\n"
    except ValueError:
        raise CommandError(
            model, "the report would hold NaN or infinite numbers; nothing was written"
        ) from None


def _print_calibration(c: dict[str, Any]) -> None:
    from app.bridges.evaluation import per_event_text

    p = c["predicted"]
    t = c["temperature"]
    scaled = f" (temperature {t:.3g})" if t != 1.0 else ""
    print(f"  calibration over {p['events']} holdout events{scaled}: {per_event_text(p)}")
    if "raw" in c:
        print(f"    raw (T = 1): {per_event_text(c['raw'])}")
    for name in ("predicted", "raw"):
        if name not in c:
            continue
        after = c[name]["belief_after"]
        label = "belief" if "raw" not in c else f"belief, {name}"
        print(
            f"    {label}: "
            + ", ".join(
                f"after {n}: tau {v['mean_tau']:.3f} KL {v['mean_kl']:.3f}"
                for n, v in after.items()
            )
        )


def _print_baselines(b: dict[str, Any], draws: int) -> None:
    print(
        "  baselines (same holdout events, same belief update):\n"
        f"  {'':<20} {'mean tau':>8} {'Wilcoxon p':>10} {'bal. acc.':>9} {'cross-ent.':>10}"
        f" {'ECE':>6}"
    )
    for name in ("mapping", "logistic", "ideal observer", "random"):
        r = b.get(name)
        if r is None:
            continue
        label = f"random ({draws} draws)" if name == "random" else name
        if "skipped" in r:
            print(f"  {label:<20} left out: {r['skipped']}")
            continue
        print(
            f"  {label:<20} {r['mean_tau']:>8.3f} {r['wilcoxon_p']:>10.3g}"
            f" {r['balanced_accuracy']:>9.3f} {r['cross_entropy']:>10.3f} {r['ece']:>6.3f}"
        )
    if "mapping_vs_logistic" in b:
        d = b["mapping_vs_logistic"]
        print(
            f"  mapping - logistic: mean tau difference {d['mean_difference']:+.3f}, paired"
            f" one-sided Wilcoxon p = {d['wilcoxon_p']:.3g} ({d['n_nonzero']} of {d['n']}"
            " participants differ)"
        )


def _priors(args: argparse.Namespace) -> int:
    from app import plots
    from app.bridges.evaluation import prior_experiment

    with _evaluation_errors(args.model, args.dataset):
        out, model, _, data, holdout, which = _load(args, PRIORS_FILES, "_priors")
        result = prior_experiment(
            model, data, holdout, repetitions=args.repetitions, seed=args.seed, lam=args.lam
        )
    result.update(model=str(args.model), dataset=str(args.dataset), evaluated_on=which)
    png = plots.png_bytes(plots.prior_curves_figure(result))
    text = _report_json(result, args.model)
    write_bytes(out / "prior_recovery.png", png)
    write_text(out / "priors.json", text)
    ns = result["n_events"]
    print(
        f"prior recovery over {result['pool_events']} holdout events,"
        f" {result['repetitions']} repetitions (mean tau of the MAP ranking)"
    )
    print(f"  {'prior':<16}" + "".join(f"{n:>7}" for n in ns))
    for name, c in result["priors"].items():
        print(f"  {name:<16}" + "".join(f"{v:>7.2f}" for v in c["tau_mean"]))
    print(f"report and plot in {out}")
    return 0
