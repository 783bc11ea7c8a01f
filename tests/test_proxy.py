"""The human-proxy test (`empathic proxy`, docs/proxy.md): scripted proxies on a simulated
17-participant dataset, kill and resume, the report's numbers by hand, bad inputs."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import wilcoxon

from app.cli import main
from app.study.proxy import (
    MASKS,
    Answers,
    Source,
    mask_assignment,
    parse_script,
    ranking_script,
    ranking_tau,
    table,
)
from belief import TRUE_HYPOTHESIS
from reaction.schema import ANNOTATION_COLUMNS

ROOT = Path(__file__).resolve().parent.parent
SEED = 3


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("proxy") / "ds"
    assert (
        main(
            [
                "simulate-dataset",
                str(out),
                "--participants",
                "17",
                "--episodes",
                "1",
                "--pool",
                "3",
                "--seed",
                "11",
            ]
        )
        == 0
    )
    return out


def gesture_ranking(m) -> list[str]:
    """A proxy that reads the simulator's annotations: each masked type scores the mean
    positive-minus-negative sentiment in the 3 s after its events."""
    pos, neg = ANNOTATION_COLUMNS.index("positive"), ANNOTATION_COLUMNS.index("negative")
    masks = mask_assignment(SEED, m.pid)
    score = {mask: 0.0 for mask in MASKS}
    ts = m.frames.timestamp
    for t, obj in zip(m.times[1:], m.pickups, strict=True):
        if obj is None:
            continue
        sel = (ts >= t + m.clock_offset) & (ts < t + m.clock_offset + 3.0)
        score[masks[obj]] += float((m.annotations[sel, pos] - m.annotations[sel, neg]).mean())
    return sorted(MASKS, key=lambda k: -score[k])


def run(args, capsys=None):
    code = main(args)
    return code, (capsys.readouterr() if capsys else None)


def test_gesture_proxy_beats_random_and_report(dataset, tmp_path, capsys):
    source = Source(dataset)
    materials = [source.material(p, SEED, 80) for p in source.participants]
    smart = [gesture_ranking(m) for m in materials]
    rng = np.random.default_rng(0)
    rand = [list(rng.permutation(MASKS)) for _ in materials]
    answers = tmp_path / "answers.json"
    for name, rankings in (("gestures", smart), ("random", rand)):
        script = tmp_path / f"{name}.keys"
        script.write_text(ranking_script(rankings, wait=20))
        code, _ = run(
            [
                "proxy",
                "run",
                str(dataset),
                "--proxy",
                name,
                "--seed",
                str(SEED),
                "--answers",
                str(answers),
                "--script",
                str(script),
            ],
            capsys,
        )
        assert code == 0
    doc = json.loads(answers.read_text())
    tau = {n: [r["tau"] for r in doc["answers"] if r["proxy"] == n] for n in ("gestures", "random")}
    assert len(tau["gestures"]) == len(tau["random"]) == 17
    expected = [
        ranking_tau(r, mask_assignment(SEED, m.pid), m.truth)
        for r, m in zip(smart, materials, strict=True)
    ]
    assert tau["gestures"] == pytest.approx(expected)
    diff = np.array(tau["gestures"]) - np.array(tau["random"])
    assert wilcoxon(diff, alternative="greater").pvalue < 0.05
    code, _ = run(["proxy", "report", str(dataset), "--answers", str(answers), "--json"], None)
    out = json.loads(capsys.readouterr().out)
    rows = {r["proxy"]: r for r in out["rows"]}
    assert rows["gestures"]["mean_tau"] == pytest.approx(np.mean(tau["gestures"]))
    assert rows["gestures"]["significant"] and out["bonferroni_threshold"] == 0.025
    plot = tmp_path / "table.png"
    assert (
        main(["proxy", "report", str(dataset), "--answers", str(answers), "--plot", str(plot)]) == 0
    )
    assert plot.read_bytes()[:4] == b"\x89PNG"


def test_table_by_hand():
    # tau 1, 1/3, 1/3, -1/3: mean 1/3; Wilcoxon ranks |d| = 1 (rank 4), 1/3 x3 (rank 2 each):
    # W+ = 4 + 2 + 2 = 8 of 10 -> exact one-sided p = P(W+ >= 8) over 2^4 sign patterns.
    t = table({"p1": [1.0, 1 / 3, 1 / 3, -1 / 3], "p2": [1.0], "mapping": [1.0, 1.0]})
    rows = {r["proxy"]: r for r in t["rows"]}
    assert rows["p1"]["mean_tau"] == pytest.approx(1 / 3)
    assert t["bonferroni_threshold"] == pytest.approx(0.025)  # 2 human proxies
    assert rows["p1"]["wilcoxon_p"] == pytest.approx(
        wilcoxon([1, 1 / 3, 1 / 3, -1 / 3], alternative="greater").pvalue
    )
    assert rows["mapping"]["mean_tau"] == 1.0


def test_masks_and_ranking_tau():
    masks = mask_assignment(0, "P01")
    assert mask_assignment(0, "P01") == masks and sorted(masks.values()) == list(MASKS)
    assert len({tuple(mask_assignment(0, f"P{i}").values()) for i in range(30)}) > 1
    best_first = [masks[o] for o in TRUE_HYPOTHESIS.ranking()]
    assert ranking_tau(best_first, masks, TRUE_HYPOTHESIS) == 1.0
    assert ranking_tau(best_first[::-1], masks, TRUE_HYPOTHESIS) == -1.0


def test_kill_and_resume(dataset, tmp_path):
    source = Source(dataset)
    pids = source.participants
    answers = tmp_path / "a.json"
    script = tmp_path / "keys"
    script.write_text(ranking_script([["A", "B", "C"]] * 3) + "sleep 60\n")
    env = dict(os.environ, PYTHONPATH=str(ROOT), SDL_VIDEODRIVER="dummy")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "app.cli",
            "proxy",
            "run",
            str(dataset),
            "--proxy",
            "k",
            "--answers",
            str(answers),
            "--script",
            str(script),
        ],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if answers.exists() and len(json.loads(answers.read_text())["answers"]) == 3:
                break
            time.sleep(0.2)
        time.sleep(0.5)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    first = json.loads(answers.read_text())["answers"]
    assert [r["participant"] for r in first] == pids[:3]
    assert not list(tmp_path.glob(".a.json.*"))
    script.write_text(ranking_script([["C", "B", "A"]] * 14))
    assert (
        main(
            [
                "proxy",
                "run",
                str(dataset),
                "--proxy",
                "k",
                "--answers",
                str(answers),
                "--script",
                str(script),
            ]
        )
        == 0
    )
    rows = Answers.open(answers).rows
    assert [r["participant"] for r in rows] == pids
    assert rows[:3] == first


def test_screenshot(dataset, tmp_path):
    shot = tmp_path / "proxy.png"
    script = tmp_path / "keys"
    script.write_text(f"wait 12\nkey 2\nkey 1\nshot {shot}\nkey escape\n")
    assert (
        main(
            [
                "proxy",
                "run",
                str(dataset),
                "--proxy",
                "s",
                "--answers",
                str(tmp_path / "s.json"),
                "--script",
                str(script),
            ]
        )
        == 0
    )
    import pygame

    assert pygame.image.load(str(shot)).get_size() == (1280, 720)


@pytest.mark.parametrize(
    "text, message",
    [
        ("key 7\n", "unknown key"),
        ("wait -1\n", "wait needs seconds"),
        ("wait nan\n", "wait needs seconds"),
        ("jump 3\n", "unknown command"),
        ("key\n", "takes one argument"),
    ],
)
def test_bad_scripts(text, message):
    with pytest.raises(ValueError, match=message):
        parse_script(text, "s")


@pytest.mark.parametrize(
    "setup, args, message",
    [
        ("none", ["run", "{ds}", "--proxy", "x", "--script", "{tmp}/missing"], "missing"),
        ("badscript", ["run", "{ds}", "--proxy", "x", "--script", "{tmp}/keys"], "unknown key"),
        ("notjson", ["report", "{ds}", "--answers", "{tmp}/a.json"], "not JSON"),
        ("foreign", ["report", "{ds}", "--answers", "{tmp}/a.json"], "not a proxy answers"),
        (
            "seed",
            ["run", "{ds}", "--proxy", "x", "--answers", "{tmp}/a.json", "--script", "{tmp}/keys"],
            "--seed",
        ),
        ("none", ["run", "{tmp}/nothing", "--proxy", "x"], "nothing"),
        ("none", ["report", "{ds}", "--answers", "{tmp}/absent.json"], "absent.json"),
        (
            "none",
            ["run", "{ds}", "--proxy", "x", "--participant", "Q9", "--answers", "{tmp}/n.json"],
            "Q9",
        ),
    ],
)
def test_bad_inputs(dataset, tmp_path, capsys, setup, args, message):
    keys = tmp_path / "keys"
    keys.write_text("key 9\n" if setup == "badscript" else "key escape\n")
    a = tmp_path / "a.json"
    if setup == "notjson":
        a.write_text("{")
    elif setup == "foreign":
        a.write_text('{"format": "other"}')
    elif setup == "seed":
        a.write_text(
            json.dumps(
                {"format": "empathic-proxy-answers/1", "seed": 5, "steps": 80, "answers": []}
            )
        )
    argv = ["proxy"] + [x.format(ds=dataset, tmp=tmp_path) for x in args]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("empathic: error: ") and message in err
