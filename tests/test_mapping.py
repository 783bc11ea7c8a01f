"""The reaction mapping: the network, its loss, model files and the original weights."""

from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from app.live.supervisor import pid_alive
from app.offline.pinned import PINNED_ENV, pinned_environment
from reaction.features import FeatureConfig
from reaction.mapping import (
    FeatureMismatchError,
    MappingConfig,
    MappingModel,
    ModelFileError,
    ReactionMapping,
    default_model_path,
    import_original,
    load_model,
    mapping_loss,
)


def expected_inputs(name, w=13):
    fau, head = np.zeros((w, 35)), np.zeros((w, 54))
    if name == "facs_ones":
        fau[:] = 1.0
    if name == "pattern":
        for t in range(w):
            fau[t] = [1.0 if (t + j) % 3 == 0 else 0.0 for j in range(35)]
            head[t] = [0.01 * (((t * 54 + j) % 17) - 8) for j in range(54)]
    return fau, head


def test_original_weights_import_reproduces_the_original_outputs(shared, tmp_path, cli):
    pkl = shared("anchor_models", "best_model.pkl")
    expected = json.loads(shared("anchor_models", "best_model_expected.json").read_text())
    out = tmp_path / "original.pt"
    code, text, _ = cli("model", "import-original", pkl, out)
    assert code == 0 and "window 13 (k=0, l=12)" in text
    model = load_model(out)
    assert model.features == FeatureConfig(k=0, l=12)
    for name, want in expected["expected"].items():
        fau, head = expected_inputs(name)
        with torch.no_grad():
            logits, aux = model.network(
                torch.tensor(fau[None], dtype=torch.float32),
                torch.tensor(head[None], dtype=torch.float32),
            )
        np.testing.assert_allclose(logits[0].numpy(), want["logits"], atol=1e-4)
        np.testing.assert_allclose(aux[0, :5].numpy(), want["aux_first5"], atol=1e-4)
        np.testing.assert_allclose(
            model.predict(fau, head, model.features)[0], want["softmax"], atol=1e-4
        )
    code, text, _ = cli("model", "info", out)
    assert code == 0 and "k=0 before and l=12 after" in text and "hidden [128, 128, 64, 8]" in text


def test_importer_reads_the_sizes_from_the_state_dict():
    net = ReactionMapping(
        MappingConfig(window=23, embed_fau=48, embed_head=16, hidden=(64, 32), aux_per_frame=10)
    )
    model = import_original(net.state_dict())
    assert (model.features.k, model.features.l) == (4, 18)  # the original online model
    c = model.config
    assert (c.window, c.embed_fau, c.embed_head, c.hidden, c.aux_per_frame) == (
        23,
        48,
        16,
        (64, 32),
        10,
    )
    odd = ReactionMapping(MappingConfig(window=17, aux_per_frame=0)).state_dict()
    with pytest.raises(ModelFileError, match="17-frame window"):
        import_original(odd)
    assert import_original(odd, k=2, l=14).config.aux_per_frame == 0
    with pytest.raises(ModelFileError, match="k \\+ 1 \\+ l = 10"):
        import_original(odd, k=2, l=7)
    with pytest.raises(ModelFileError, match=r"no 'facs_input\.weight'"):
        import_original({"fc.weight": torch.zeros(2, 2)})


def test_model_file_round_trip(tmp_path):
    torch.manual_seed(0)
    features = FeatureConfig(k=2, l=6)
    model = MappingModel(
        ReactionMapping(MappingConfig(window=9)),
        features,
        {"trained_on": "unit test", "history": [{"epoch": 1, "test_ce": 1.0}]},
    )
    model.network.eval()
    path = tmp_path / "m.pt"
    model.save(path)
    loaded = MappingModel.load(path)
    rng = np.random.default_rng(0)
    fau, head = rng.random((5, 9, 35)), rng.normal(size=(5, 9, 54))
    np.testing.assert_array_equal(
        model.predict(fau, head, features), loaded.predict(fau, head, features)
    )
    assert loaded.metadata == model.metadata and loaded.features == features
    # the file holds plain types only: it loads with weights_only, nothing is unpickled
    payload = torch.load(path, weights_only=True)
    assert payload["format"] == "empathic-mapping/1"


def _networks(n, config=None, seed=0):
    torch.manual_seed(seed)
    nets = [ReactionMapping(config or MappingConfig(window=9)) for _ in range(n)]
    for net in nets:
        # BatchNorm's running statistics start at 0 and 1; move them so eval mode matters
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm1d):
                m.running_mean.normal_(0, 0.1)
                m.running_var.uniform_(0.5, 2.0)
        net.eval()
    return nets


def _windows(n=6, w=9, seed=0):
    rng = np.random.default_rng(seed)
    return rng.integers(0, 2, (n, w, 35)).astype(np.float64), rng.normal(size=(n, w, 54))


def _softmax_of(net, fau, head, t=1.0):
    with torch.no_grad():
        logits, _ = net.eval()(
            torch.as_tensor(fau, dtype=torch.float32), torch.as_tensor(head, dtype=torch.float32)
        )
    return torch.softmax(logits if t == 1.0 else logits / t, dim=1).numpy().astype(np.float64)


def test_predict_without_a_temperature_is_the_networks_softmax_bit_for_bit():
    (net,) = _networks(1)
    features = FeatureConfig(k=2, l=6)
    fau, head = _windows()
    model = MappingModel(net, features)
    assert model.temperature == 1.0 and model.members == [net]
    np.testing.assert_array_equal(model.predict(fau, head, features), _softmax_of(net, fau, head))
    hot = MappingModel(net, features, temperature=2.5)
    np.testing.assert_allclose(
        hot.predict(fau, head, features), _softmax_of(net, fau, head, 2.5), rtol=1e-6
    )
    for bad in (0.0, -1.0, float("nan"), float("inf"), "2"):
        with pytest.raises(ValueError, match="'temperature' must be a finite number > 0"):
            MappingModel(net, features, temperature=bad)


def test_an_ensemble_predicts_the_mean_of_its_members_probabilities():
    nets = _networks(3)
    features = FeatureConfig(k=2, l=6)
    fau, head = _windows()
    mean = np.mean([_softmax_of(n, fau, head) for n in nets], axis=0)
    model = MappingModel.ensemble(nets, features)
    assert model.network is nets[0] and model.n_parameters() == 3 * model.config.n_parameters
    np.testing.assert_allclose(model.predict(fau, head, features), mean, rtol=1e-6)
    # the temperature scales the log of the mean: exactly what calibration fits
    hot = MappingModel.ensemble(nets, features, temperature=0.7)
    want = np.exp(np.log(mean) / 0.7)
    np.testing.assert_allclose(
        hot.predict(fau, head, features), want / want.sum(1, keepdims=True), rtol=1e-5
    )
    with pytest.raises(ValueError, match="same sizes"):
        MappingModel.ensemble([nets[0], ReactionMapping(MappingConfig(window=9, hidden=(8,)))],
                              features)  # fmt: skip
    with pytest.raises(ValueError, match="first ensemble member"):
        MappingModel(nets[0], features, members=[nets[1], nets[0]])


@pytest.mark.parametrize("members,temperature", [(1, 1.7), (3, 1.0), (3, 0.6)])
def test_model_files_keep_the_temperature_and_every_member(tmp_path, members, temperature):
    features = FeatureConfig(k=2, l=6)
    model = MappingModel.ensemble(_networks(members), features, {"x": 1}, temperature)
    path = tmp_path / "m.pt"
    model.save(path)
    loaded = MappingModel.load(path)
    assert loaded.temperature == temperature and len(loaded.members) == members
    fau, head = _windows()
    np.testing.assert_array_equal(
        model.predict(fau, head, features), loaded.predict(fau, head, features)
    )
    payload = torch.load(path, weights_only=True)
    assert payload["temperature"] == temperature
    # one network keeps the single state dict every earlier version wrote
    assert ("state_dict" in payload) == (members == 1) and ("members" in payload) == (members > 1)


def test_model_files_of_before_temperatures_and_ensembles_still_load(tmp_path):
    (net,) = _networks(1)
    features = FeatureConfig(k=2, l=6)
    old = {
        "format": "empathic-mapping/1",
        "mapping_config": net.config.to_dict(),
        "feature_config": features.to_dict(),
        "metadata": {"trained_on": "an old version"},
        "state_dict": dict(net.state_dict()),
    }
    path = tmp_path / "old.pt"
    torch.save(old, path)
    loaded = MappingModel.load(path)
    assert loaded.temperature == 1.0 and len(loaded.members) == 1
    fau, head = _windows()
    np.testing.assert_array_equal(loaded.predict(fau, head, features), _softmax_of(net, fau, head))


def test_features_made_with_another_config_are_refused(tmp_path):
    model = MappingModel(ReactionMapping(MappingConfig()), FeatureConfig())
    fau, head = np.zeros((1, 13, 35)), np.zeros((1, 13, 54))
    with pytest.raises(FeatureMismatchError, match="binarize_threshold: got None"):
        model.predict(fau, head, FeatureConfig(binarize_threshold=None))
    with pytest.raises(FeatureMismatchError, match="k: got 1"):
        model.predict(fau, head, FeatureConfig(k=1, l=11))
    with pytest.raises(ValueError, match="does not fit the network"):
        MappingModel(ReactionMapping(MappingConfig(window=13)), FeatureConfig(k=3, l=12))


def test_wrong_or_corrupt_model_files_are_clear_errors(tmp_path, shared):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"\x00\x01 definitely not a model")
    with pytest.raises(ModelFileError, match="not a torch zip archive"):
        MappingModel.load(junk)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(ModelFileError, match="not an empathic-mapping/1 model file"):
        MappingModel.load(other)
    with pytest.raises(ModelFileError, match="import-original"):
        MappingModel.load(shared("anchor_models", "best_model.pkl"))
    with pytest.raises(ModelFileError, match="no such model file"):
        MappingModel.load(tmp_path / "missing.pt")
    good = tmp_path / "good.pt"
    MappingModel(ReactionMapping(MappingConfig()), FeatureConfig()).save(good)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[:5000])
    with pytest.raises(ModelFileError, match=r"not a torch zip archive|corrupt"):
        MappingModel.load(truncated)


def test_model_commands_on_bad_files_print_errors(tmp_path, cli):
    bad = tmp_path / "bad.pkl"
    bad.write_text("hello")
    code, _, err = cli("model", "import-original", bad, tmp_path / "o.pt")
    assert code == 2 and "bad.pkl" in err
    code, _, err = cli("model", "info", bad)
    assert code == 2 and f"empathic: error: {bad}: not a model file" in err


def test_the_three_part_loss_by_hand():
    logits = torch.tensor([[2.0, 0.0, -1.0], [0.0, 0.0, 3.0]])
    labels = torch.tensor([0, 2])
    total, parts = mapping_loss(logits, labels, lambda1=2.0, lambda2=0.0)
    ce = torch.nn.functional.cross_entropy(logits, labels)
    neg = torch.logsumexp(logits[:, :2], 1)
    p_pos = torch.sigmoid(logits[:, 2] - neg)
    bce = -(torch.log(1 - p_pos[0]) + torch.log(p_pos[1])) / 2
    assert float(parts["ce"]) == pytest.approx(float(ce), rel=1e-6)
    assert float(parts["bce"]) == pytest.approx(float(bce), rel=1e-5)
    assert float(total) == pytest.approx(float(ce + 2 * bce), rel=1e-5)
    aux, target = torch.ones(2, 4), torch.zeros(2, 4)
    total2, parts2 = mapping_loss(logits, labels, aux, target, lambda1=2.0, lambda2=0.5)
    assert float(parts2["aux"]) == pytest.approx(1.0) and float(total2) == pytest.approx(
        float(total) + 0.5, rel=1e-5
    )


def test_ablation_networks_drop_an_input():
    fau_only = ReactionMapping(MappingConfig(embed_head=0))
    head_only = ReactionMapping(MappingConfig(embed_fau=0, aux_per_frame=0))
    assert not hasattr(fau_only, "pose_input") and not hasattr(head_only, "facs_input")
    logits, aux = head_only.eval()(torch.zeros(2, 13, 35), torch.zeros(2, 13, 54))
    assert logits.shape == (2, 3) and aux is None
    with pytest.raises(ValueError, match="at least one"):
        MappingConfig(embed_fau=0, embed_head=0)


def test_the_shipped_default_mapping_says_it_learned_from_simulated_participants(cli):
    model = load_model()
    assert "SIMULATED" in model.metadata["trained_on"]
    assert model.features == FeatureConfig()
    assert "build-default" in model.metadata["rebuild"]
    # 'default' names the packaged model wherever a model file is asked for
    assert load_model("default").metadata == model.metadata
    code, out, _ = cli("model", "info", "default")
    assert code == 0 and str(default_model_path()) in out and "SIMULATED" in out


# Machines with fewer instruction sets, simulated by capping what the process running
# 'empathic model build-default' may use (torch reads ATEN_CPU_CAPABILITY when it is imported,
# so each build is a process of its own): the build must give the same file under every one.
MACHINES = {
    "default": {
        "ATEN_CPU_CAPABILITY": "default",
        "MKL_ENABLE_INSTRUCTIONS": "SSE4_2",
        "ONEDNN_MAX_CPU_ISA": "SSE41",
    },
    "avx2": {
        "ATEN_CPU_CAPABILITY": "avx2",
        "MKL_ENABLE_INSTRUCTIONS": "AVX2",
        "ONEDNN_MAX_CPU_ISA": "AVX2",
    },
    "avx512": {
        "ATEN_CPU_CAPABILITY": "avx512",
        "MKL_ENABLE_INSTRUCTIONS": "AVX512",
        "ONEDNN_MAX_CPU_ISA": "AVX512_CORE",
    },
}


def machines_here() -> list[str]:
    """The MACHINES this CPU can stand in for: torch's capability here and those below it."""
    best, names = torch.backends.cpu.get_cpu_capability().lower(), list(MACHINES)
    return names[: names.index(best) + 1] if best in names else ["default"]


def start_build(out, tmp, env=None):
    """'empathic model build-default --out OUT' as a user runs it, in a process of its own
    (stdout and stderr in files beside OUT; TMPDIR is ``tmp``)."""
    tmp.mkdir(parents=True, exist_ok=True)
    with open(f"{out}.stdout", "wb") as stdout, open(f"{out}.stderr", "wb") as stderr:
        return subprocess.Popen(
            [sys.executable, "-m", "app.cli", "model", "build-default", "--out", str(out)],
            stdin=subprocess.DEVNULL,
            stdout=stdout,
            stderr=stderr,
            env={**os.environ, **(env or {}), "TMPDIR": str(tmp)},
        )


def output(out, stream: str) -> str:
    return Path(f"{out}.{stream}").read_text(errors="replace")


def stop(processes) -> None:
    """Interrupt what is still running, as a Ctrl-C would; SIGKILL what ignores it."""
    for p in processes:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    for p in processes:
        try:
            p.wait(timeout=30)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def children_of(pid: int) -> list[int]:
    found = []
    for path in Path("/proc").glob("[0-9]*/stat"):
        try:
            ppid = int(path.read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        if ppid == pid:
            found.append(int(path.parent.name))
    return found


def started_build(process, tmp) -> int:
    """The build process that ``process`` started, once it simulates its dataset."""
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and process.poll() is None:
        children = children_of(process.pid)
        if children and list(tmp.glob("empathic-build-*/*/simulated")):
            return children[0]
        time.sleep(0.2)
    raise AssertionError(f"no build process started (exit {process.poll()})")


def assert_same_build(fresh, shipped) -> None:
    assert len(shipped.members) == len(fresh.members) == 4
    assert fresh.temperature == shipped.temperature == 1.0
    assert fresh.config.dropout == shipped.config.dropout == 0.3

    def runs(model):  # the runs' report, less how long they took
        report = dict(model.metadata["runs"])
        report["per_run"] = [
            {k: v for k, v in r.items() if k != "seconds"} for r in report["per_run"]
        ]
        return report

    assert runs(fresh) == runs(shipped)
    assert fresh.metadata["best_epoch"] == shipped.metadata["best_epoch"]
    assert fresh.metadata["split"]["holdout"] == shipped.metadata["split"]["holdout"]
    assert fresh.metadata["dataset"]["fingerprint"] == shipped.metadata["dataset"]["fingerprint"]
    assert [h["test_ce"] for h in fresh.metadata["history"]] == [
        h["test_ce"] for h in shipped.metadata["history"]
    ]
    for mine, theirs in zip(fresh.members, shipped.members, strict=True):
        a, b = mine.state_dict(), theirs.state_dict()
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.timeout(900)
def test_build_default_reproduces_the_shipped_default_on_every_capability(tmp_path):
    # the shipped file must be what the one documented command makes, whatever the machine:
    # one full build per capability this CPU has (each simulates 17 x 3 episodes and trains
    # 4 seeds: 1.5 minutes alone; run at once, about 2.5 minutes on two cores)
    names = machines_here()
    builds = {name: (tmp_path / name / "default.pt", tmp_path / name / "tmp") for name in names}
    processes = {}
    try:
        for name, (out, tmp) in builds.items():
            processes[name] = start_build(out, tmp, MACHINES[name])
        codes = {name: p.wait() for name, p in processes.items()}
    finally:
        stop(processes.values())
    shipped = load_model()
    for name, (out, tmp) in builds.items():
        err = output(out, "stderr")
        assert codes[name] == 0, f"{name}: {err[-2000:]}"
        assert "training" in err and f"wrote {out}" in output(out, "stdout")  # progress shown
        assert_same_build(load_model(out), shipped)
        assert list(tmp.iterdir()) == []  # its simulated dataset is gone


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="finds processes in /proc")
def test_an_interrupted_build_stops_and_reaps_its_build_process(tmp_path):
    out, tmp = tmp_path / "default.pt", tmp_path / "tmp"
    process = start_build(out, tmp)
    try:
        child = started_build(process, tmp)
        process.send_signal(signal.SIGINT)  # Ctrl-C reaches the command, not its child
        code = process.wait(timeout=60)
    finally:
        stop([process])
    err = output(out, "stderr")
    assert code == 130 and err.count("empathic: interrupted") == 1, err[-2000:]
    assert "Traceback" not in err
    assert not pid_alive(child) and not out.exists() and list(tmp.iterdir()) == []


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="finds processes in /proc")
def test_a_build_process_that_dies_is_a_clear_error(tmp_path):
    out, tmp = tmp_path / "default.pt", tmp_path / "tmp"
    process = start_build(out, tmp)
    try:
        child = started_build(process, tmp)
        os.kill(child, signal.SIGKILL)
        code = process.wait(timeout=60)
    finally:
        stop([process])
    err = output(out, "stderr")
    assert code == 2 and "Traceback" not in err, err[-2000:]
    assert f"error: model build-default: the build process (pid {child}) was killed by" in err
    # what it could not clean up itself, the command did
    assert not out.exists() and list(tmp.iterdir()) == []


def test_the_build_environment_pins_the_kernels_whatever_the_callers():
    caller = {
        "LANG": "C.UTF-8",  # an unrelated variable: kept
        "ATEN_CPU_CAPABILITY": "avx512",
        "MKL_CBWR": "AVX512",
        "MKL_ENABLE_INSTRUCTIONS": "AVX512",
        "ONEDNN_MAX_CPU_ISA": "AVX512_CORE",
        "NPY_ENABLE_CPU_FEATURES": "AVX512F",
        "OMP_NUM_THREADS": "16",
    }
    env = pinned_environment(caller)
    assert env["LANG"] == "C.UTF-8"
    assert {k: env[k] for k in PINNED_ENV} == PINNED_ENV  # ATEN_CPU_CAPABILITY=default, ...
    dropped = {"MKL_ENABLE_INSTRUCTIONS", "ONEDNN_MAX_CPU_ISA", "NPY_ENABLE_CPU_FEATURES"}
    assert not dropped & set(env)
    assert pinned_environment({}) == pinned_environment({"ONEDNN_MAX_CPU_ISA": "AVX2"})


def test_a_build_outside_its_pinned_process_is_refused(tmp_path, cli):
    out = tmp_path / "default.pt"
    code, _, err = cli("model", "build-default", "--out", out, "--pinned-child")
    assert code == 2 and "error: model build-default: the build process is not pinned" in err
    assert not out.exists()


def test_build_default_checks_its_outputs_before_the_work(tmp_path, cli):
    out = tmp_path / "default.pt"
    out.write_bytes(b"keep")
    code, _, err = cli("model", "build-default", "--out", out)
    assert code == 2 and f"empathic: error: {out}:" in err and "--force" in err
    assert out.read_bytes() == b"keep" and "simulating" not in err
    code, _, err = cli(
        "model", "build-default", "--out", tmp_path / "no" / "x.pt", "--device", "foo"
    )
    assert code == 2 and "not a device" in err


def _zip(path, entries, compression=zipfile.ZIP_STORED):
    with zipfile.ZipFile(path, "w", compression) as z:
        for name, data in entries.items():
            if isinstance(data, int):  # that many zero bytes, streamed: a compressed bomb
                with z.open(name, "w") as f:
                    chunk = bytes(1 << 20)
                    for _ in range(data >> 20):
                        f.write(chunk)
            else:
                z.writestr(name, data)


def _payload(**change):
    model = MappingModel(ReactionMapping(MappingConfig()), FeatureConfig())
    payload = {
        "format": "empathic-mapping/1",
        "mapping_config": model.config.to_dict(),
        "feature_config": model.features.to_dict(),
        "metadata": {},
        "state_dict": dict(model.network.state_dict()),
    }
    for key, value in change.items():
        if key in ("hidden", "dropout", "window"):
            payload["mapping_config"] = {**payload["mapping_config"], key: value}
        elif key == "k":
            payload["feature_config"] = {**payload["feature_config"], "k": value}
        elif key == "nan":
            sd = payload["state_dict"]
            sd["out.weight"] = torch.full_like(sd["out.weight"], float("nan"))
        else:
            payload[key] = value
    return payload


def _members_payload(members, **change):
    payload = _payload(**change)
    del payload["state_dict"]
    return {**payload, "members": members}


def _other_sizes():
    return dict(ReactionMapping(MappingConfig(hidden=(16, 8))).state_dict())


HOSTILE_MODELS = {
    "empty file": lambda p: p.write_bytes(b""),
    "text": lambda p: p.write_text("hello"),
    "a folder": lambda p: p.mkdir(),
    "a zip of garbage": lambda p: _zip(p, {"a/data.pkl": b"\x80\x02garbage"}),
    "a corrupt zip": lambda p: p.write_bytes(
        b"PK\x03\x04" + bytes(100) + b"PK\x05\x06" + bytes(18)
    ),
    "a zip bomb": lambda p: _zip(p, {"a/data/0": 300 << 20}, zipfile.ZIP_DEFLATED),
    "hidden widths of 10**6": lambda p: torch.save(_payload(hidden=[10**6] * 4), p),
    "hidden as strings": lambda p: torch.save(_payload(hidden=["a", "b"]), p),
    "dropout as a string": lambda p: torch.save(_payload(dropout="high"), p),
    "k negative": lambda p: torch.save(_payload(k=-3), p),
    "config not a dict": lambda p: torch.save(_payload(mapping_config=[1, 2]), p),
    "state dict not a dict": lambda p: torch.save(_payload(state_dict=[1]), p),
    "metadata not a dict": lambda p: torch.save(_payload(metadata="x"), p),
    "NaN weights": lambda p: torch.save(_payload(nan=True), p),
    "weights of other sizes": lambda p: torch.save(_payload(window=9), p),
    "temperature NaN": lambda p: torch.save(_payload(temperature=float("nan")), p),
    "temperature 0": lambda p: torch.save(_payload(temperature=0.0), p),
    "temperature negative": lambda p: torch.save(_payload(temperature=-1.5), p),
    "temperature infinite": lambda p: torch.save(_payload(temperature=float("inf")), p),
    "temperature a string": lambda p: torch.save(_payload(temperature="warm"), p),
    "temperature a bool": lambda p: torch.save(_payload(temperature=True), p),
    "members empty": lambda p: torch.save(_members_payload([]), p),
    "members not a list": lambda p: torch.save(_members_payload({"a": 1}), p),
    "a member not a state dict": lambda p: torch.save(_members_payload(["x"]), p),
    "members beside a state dict": lambda p: torch.save(
        {**_payload(), "members": [_payload()["state_dict"]]}, p
    ),
    "a member with NaN weights": lambda p: torch.save(
        _members_payload([_payload()["state_dict"], _payload(nan=True)["state_dict"]]), p
    ),
    "a member of other sizes": lambda p: torch.save(
        _members_payload([_payload()["state_dict"], _other_sizes()]), p
    ),
    # each network is allowed, together they are too many: refused before one is allocated
    "members of 12 M parameters in all": lambda p: torch.save(
        _members_payload([{}] * 10, hidden=[1000, 1000]), p
    ),
}


@pytest.mark.parametrize("case", sorted(HOSTILE_MODELS))
def test_hostile_model_files_are_refused_by_every_model_command(case, tmp_path, cli):
    bad = tmp_path / "bad.pt"
    HOSTILE_MODELS[case](bad)
    keep = tmp_path / "keep.pt"
    keep.write_bytes(b"keep")
    for args in (("model", "info", bad), ("model", "import-original", bad, keep, "--force")):
        code, _, err = cli(*args)
        assert code == 2 and f"empathic: error: {bad}:" in err, (args, err)
    assert keep.read_bytes() == b"keep"
    with pytest.raises(ModelFileError) as e:
        MappingModel.load(bad)
    key = case.split()[0] if case.split()[0] in ("temperature", "members") else None
    if key == "temperature":
        assert "'temperature' must be a finite number > 0" in str(e.value)
    elif key == "members" or "member" in case:
        assert "member" in str(e.value), str(e.value)


def test_a_config_asking_for_gigabytes_is_refused_before_allocating():
    with pytest.raises(ValueError, match="parameters"):
        MappingConfig(hidden=(10**6, 10**6))
    with pytest.raises(ValueError, match="'hidden' must be a list of an integer values"):
        MappingConfig.from_dict({"hidden": ["a"]})


def test_import_original_follows_the_output_contract(shared, tmp_path, cli):
    pkl = shared("anchor_models", "best_model.pkl")
    out = tmp_path / "m.json"  # a model path ending in .json: its summary must not replace it
    assert cli("model", "import-original", pkl, out)[0] == 0
    assert (tmp_path / "m.json.summary.json").is_file()
    load_model(out)
    before = out.read_bytes()
    code, _, err = cli("model", "import-original", pkl, out)
    assert code == 2 and "--force" in err and out.read_bytes() == before
    link = tmp_path / "link.pt"
    link.symlink_to(out)
    code, _, err = cli("model", "import-original", pkl, link, "--force")
    assert code == 2 and "symbolic link" in err and out.read_bytes() == before
    code, _, err = cli("model", "import-original", out, out, "--force")
    assert code == 2 and "also an input" in err and out.read_bytes() == before
    code, _, err = cli("model", "import-original", pkl, tmp_path / "x.pt", "--k", "-1")
    assert code == 2 and "empathic: error:" in err


def test_a_model_save_never_renames_over_a_fifo(tmp_path):
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    with pytest.raises(ModelFileError, match="not a regular file"):
        MappingModel(ReactionMapping(MappingConfig()), FeatureConfig()).save(fifo)
    assert stat.S_ISFIFO(fifo.lstat().st_mode) and sorted(p.name for p in tmp_path.iterdir()) == [
        "fifo"
    ]


def test_a_cut_torch_message_never_ends_mid_word(tmp_path):
    bad = tmp_path / "bad.pt"
    _zip(bad, {"archive/data.pkl": b"\x80\x02" + b"x" * 50, "archive/version": b"3\n"})
    with pytest.raises(ModelFileError) as e:
        MappingModel.load(bad)
    text = str(e.value)
    assert text.endswith(")") and (" ..." in text or len(text) < 260)


# HOSTILE_MODELS' cases that torch.save writes, again in the legacy format (torch < 1.6); the
# others are zip archives or no torch file at all, the same in either format
ZIP_OR_NO_TORCH_FILE = {
    "empty file",
    "text",
    "a folder",
    "a zip of garbage",
    "a corrupt zip",
    "a zip bomb",
}


@pytest.mark.parametrize("case", sorted(HOSTILE_MODELS.keys() - ZIP_OR_NO_TORCH_FILE))
def test_hostile_model_files_in_the_legacy_format_are_refused_too(case, tmp_path, cli, monkeypatch):
    assert HOSTILE_MODELS.keys() >= ZIP_OR_NO_TORCH_FILE  # the names above are still cases
    save, saved = torch.save, []

    def save_legacy(obj, f):
        saved.append(f)
        save(obj, f, _use_new_zipfile_serialization=False)

    monkeypatch.setattr(torch, "save", save_legacy)
    test_hostile_model_files_are_refused_by_every_model_command(case, tmp_path, cli)
    assert saved[:1] == [tmp_path / "bad.pt"]  # the hostile file itself was written legacy
