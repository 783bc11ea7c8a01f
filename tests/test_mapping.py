"""The reaction mapping: the network, its loss, model files and the original weights."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from reaction.features import FeatureConfig
from reaction.mapping import (
    FeatureMismatchError,
    MappingConfig,
    MappingModel,
    ModelFileError,
    ReactionMapping,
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
    with pytest.raises(ModelFileError, match="not a readable model file"):
        MappingModel.load(junk)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(ModelFileError, match="not an empathic-mapping/1 model file"):
        MappingModel.load(other)
    with pytest.raises(ModelFileError, match="import-original"):
        MappingModel.load(shared("anchor_models", "best_model.pkl"))
    with pytest.raises(ModelFileError, match="no such file"):
        MappingModel.load(tmp_path / "missing.pt")
    good = tmp_path / "good.pt"
    MappingModel(ReactionMapping(MappingConfig()), FeatureConfig()).save(good)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[:5000])
    with pytest.raises(ModelFileError, match="not a readable model file"):
        MappingModel.load(truncated)


def test_model_commands_on_bad_files_print_errors(tmp_path, cli):
    bad = tmp_path / "bad.pkl"
    bad.write_text("hello")
    code, _, err = cli("model", "import-original", bad, tmp_path / "o.pt")
    assert code == 2 and "bad.pkl" in err
    code, _, err = cli("model", "info", bad)
    assert code == 2 and "not a readable model file" in err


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


def test_the_shipped_default_mapping_says_it_learned_from_simulated_participants():
    model = load_model()
    assert "SIMULATED" in model.metadata["trained_on"]
    assert model.features == FeatureConfig()
    assert "build-default" in model.metadata["rebuild"]
