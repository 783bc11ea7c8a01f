"""Weights saved by torch before 1.6, in its legacy (non-zip) format, as the original EMPATHIC
code saved its online model: they import like zip files, loaded with weights_only, and a
crafted legacy file is refused before torch allocates what it declares.

A legacy file is five pickles - magic number, format version, system info, the object, its
storage keys - then each storage as its element count (8 bytes) and raw bytes. The object's
pickle names each storage as ``("storage", type, key, location, numel, view)``, and torch
allocates ``numel`` elements for it before it reads any data.
"""

from __future__ import annotations

import collections
import io
import os
import pickle
import struct
from pathlib import Path

import pytest
import torch

from reaction import mapping
from reaction.features import FeatureConfig
from reaction.mapping import (
    MappingConfig,
    MappingModel,
    ModelFileError,
    ReactionMapping,
    load_model,
    read_torch_file,
)

MAGIC = 0x1950A86A20F9469CFC6C  # torch.serialization.MAGIC_NUMBER
VERSION = 1001  # torch.serialization.PROTOCOL_VERSION
HUGE = 2**48  # elements: more than any machine's address space holds as float32


def save_legacy(obj, path: Path) -> Path:
    torch.save(obj, path, _use_new_zipfile_serialization=False)
    assert path.read_bytes()[:2] != b"PK"  # really the legacy format
    return path


class _Ref:
    """Pickled as the persistent id ``pid`` (a storage, for torch)."""

    def __init__(self, pid):
        self.pid = pid


class _Pickler(pickle.Pickler):
    def persistent_id(self, obj):
        return obj.pid if isinstance(obj, _Ref) else None


class _Call:
    """Pickled as the call ``func(*args)``: what the unpickler would run."""

    def __init__(self, func, *args):
        self.func, self.args = func, args

    def __reduce__(self):
        return self.func, self.args


def _tensor(key: str, numel: int, storage=torch.FloatStorage, location: str = "cpu") -> _Call:
    """A 1-d tensor on the storage ``key`` of ``numel`` elements, pickled as torch.save does."""
    pid = ("storage", storage, key, location, numel, None)
    return _Call(
        torch._utils._rebuild_tensor_v2,
        _Ref(pid),
        0,
        (numel,),
        (1,),
        False,
        collections.OrderedDict(),
    )


def _floats(*values: float) -> bytes:
    """A float32 storage's record: its element count, then its bytes."""
    return struct.pack("<q", len(values)) + struct.pack(f"<{len(values)}f", *values)


def write_legacy(
    path: Path, obj, keys=None, data=b"", magic=MAGIC, version=VERSION, sys_info=None
) -> Path:
    """A legacy file laid out by hand, each part given (``keys``: a list, as torch writes)."""
    out = io.BytesIO()
    for part in (magic, version, {"protocol_version": VERSION} if sys_info is None else sys_info):
        pickle.dump(part, out, protocol=2)
    _Pickler(out, protocol=2).dump(obj)
    pickle.dump([] if keys is None else keys, out, protocol=2)
    out.write(data)
    path.write_bytes(out.getvalue())
    return path


def _state(model: MappingModel) -> dict[str, torch.Tensor]:
    return model.network.state_dict()


def _same_weights(a: MappingModel, b: MappingModel) -> bool:
    sa, sb = _state(a), _state(b)
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def test_an_original_state_dict_saved_by_old_torch_imports_as_the_zip_one(tmp_path, cli):
    # the original layout, sized as the original's online model (W = 23: k = 4, l = 18)
    torch.manual_seed(0)
    net = ReactionMapping(
        MappingConfig(window=23, embed_fau=48, embed_head=16, hidden=(64, 32), aux_per_frame=10)
    )
    state = net.state_dict()
    torch.save(state, tmp_path / "zip.pkl")
    save_legacy(state, tmp_path / "legacy.pkl")
    outputs = {}
    for name in ("zip", "legacy"):
        code, out, err = cli(
            "model", "import-original", tmp_path / f"{name}.pkl", tmp_path / f"{name}.pt"
        )
        assert code == 0, err
        outputs[name] = out.replace(str(tmp_path / f"{name}.pt"), "OUT")
    assert outputs["zip"] == outputs["legacy"] and "window 23 (k=4, l=18)" in outputs["legacy"]
    a, b = load_model(tmp_path / "zip.pt"), load_model(tmp_path / "legacy.pt")
    assert _same_weights(a, b) and a.features == b.features and a.config == b.config
    assert all(torch.equal(v, state[k]) for k, v in _state(b).items())


def test_the_original_weights_resaved_by_old_torch_import_to_identical_weights(
    shared, tmp_path, cli
):
    pkl = shared("anchor_models", "best_model.pkl")  # zip format, saved from a GPU
    state = torch.load(pkl, map_location="cpu", weights_only=True)
    legacy = save_legacy(state, tmp_path / "best_model.pkl")
    for source, out in ((pkl, tmp_path / "zip.pt"), (legacy, tmp_path / "legacy.pt")):
        code, text, err = cli("model", "import-original", source, out)
        assert code == 0 and "window 13 (k=0, l=12)" in text, err
    a, b = load_model(tmp_path / "zip.pt"), load_model(tmp_path / "legacy.pt")
    assert _same_weights(a, b) and a.features == b.features and a.config == b.config


def test_a_legacy_file_saved_on_a_gpu_loads_on_the_cpu(tmp_path):
    # the original study trained on a GPU: its storages are torch.cuda ones, at cuda:0
    path = write_legacy(
        tmp_path / "gpu.pkl",
        {"w": _tensor("0", 3, torch.cuda.FloatStorage, "cuda:0")},
        ["0"],
        _floats(1, 2, 3),
    )
    weights = read_torch_file(path)["w"]
    assert weights.device.type == "cpu" and weights.tolist() == [1.0, 2.0, 3.0]


def test_a_model_file_in_the_legacy_format_loads(tmp_path):
    model = MappingModel(ReactionMapping(MappingConfig(window=9)), FeatureConfig(k=2, l=6))
    model.save(tmp_path / "m.pt")
    path = save_legacy(torch.load(tmp_path / "m.pt", weights_only=True), tmp_path / "old.pt")
    assert _same_weights(MappingModel.load(path), model)


def _cut(keep: int):
    """A legacy file of 4,000 bytes of weights after some 600 of pickles, cut to ``keep``
    bytes (or to all but ``-keep``)."""

    def make(p):
        save_legacy({"w": torch.arange(1000.0)}, p)
        p.write_bytes(p.read_bytes()[:keep])

    return make


def _flip_magic(p):
    save_legacy({"w": torch.zeros(3)}, p)
    data = bytearray(p.read_bytes())
    data[6] ^= 0x01  # a byte of the magic number's LONG1 (after PROTO 2, LONG1, length)
    p.write_bytes(bytes(data))


# name -> (how to make the file, words its error holds)
LEGACY_HOSTILE = {
    "declares 1 PiB in 200 bytes": (
        lambda p: write_legacy(p, {"w": _tensor("0", HUGE)}, ["0"], struct.pack("<q", HUGE)),
        "declares 1,125,899,906,842,632 bytes",
    ),
    "a storage declaring more than its data": (
        lambda p: write_legacy(p, {"w": _tensor("0", 30)}, ["0"], _floats(1, 2, 3)),
        "declares 128 bytes of weights but holds 20",
    ),
    "cut in its data": (_cut(-100), "(truncated, or crafted)"),
    "cut in its pickle": (_cut(300), "a corrupt"),
    "cut after its magic number": (lambda p: p.write_bytes(pickle.dumps(MAGIC, 2)), "corrupt"),
    "a wrong magic number": (_flip_magic, "magic number"),
    "a pickle of an int, not torch's": (
        lambda p: write_legacy(p, {}, magic=12345),
        "magic number",
    ),
    "an unknown format version": (
        lambda p: write_legacy(p, {}, version=1000),
        "unknown format version",
    ),
    "a storage without data": (
        lambda p: write_legacy(p, {"w": _tensor("0", 3)}, [], b""),
        "a storage without data",
    ),
    "data for a storage never declared": (
        lambda p: write_legacy(p, {}, ["0"], _floats(1.0)),
        "never declared",
    ),
    "a storage of an unknown type": (
        lambda p: write_legacy(
            p, {"w": _tensor("0", 1, torch.UntypedStorage)}, ["0"], _floats(1.0)
        ),
        "unknown type",
    ),
    "a storage of a negative size": (
        lambda p: write_legacy(p, {"w": _tensor("0", -1)}, ["0"], b""),
        "storage reference",
    ),
    "an int as a storage reference": (
        lambda p: write_legacy(p, {"w": _Ref(7)}, [], b""),
        "storage reference",
    ),
    "storage keys not a list": (
        lambda p: write_legacy(p, {"w": _tensor("0", 1)}, ("0",), _floats(1.0)),
        "not a list",
    ),
}


@pytest.mark.parametrize("case", sorted(LEGACY_HOSTILE))
def test_crafted_legacy_files_are_refused_before_torch_reads_them(case, tmp_path, cli, monkeypatch):
    make, words = LEGACY_HOSTILE[case]
    bad = tmp_path / "bad.pkl"
    make(bad)

    def no_torch_load(*args, **kwargs):
        raise AssertionError("torch.load was reached")

    monkeypatch.setattr(torch, "load", no_torch_load)
    keep = tmp_path / "keep.pt"
    keep.write_bytes(b"keep")
    for args in (("model", "info", bad), ("model", "import-original", bad, keep, "--force")):
        code, _, err = cli(*args)
        assert code == 2 and f"empathic: error: {bad}: " in err and words in err, (args, err)
    assert keep.read_bytes() == b"keep"
    with pytest.raises(ModelFileError, match=f"^{bad}: "):
        MappingModel.load(bad)


def test_a_legacy_file_larger_than_the_bound_is_refused_unparsed(tmp_path, monkeypatch):
    path = save_legacy({"w": torch.zeros(1000)}, tmp_path / "big.pt")
    monkeypatch.setattr(mapping, "MAX_MODEL_BYTES", path.stat().st_size - 1)
    with pytest.raises(ModelFileError, match=r"holds [\d,]+ bytes \(at most"):
        read_torch_file(path)
    monkeypatch.setattr(mapping, "MAX_MODEL_BYTES", path.stat().st_size)
    assert read_torch_file(path)["w"].shape == (1000,)


@pytest.mark.timeout(30)
def test_a_fifo_put_in_place_after_the_path_check_is_refused_without_blocking(
    tmp_path, monkeypatch
):
    fifo = tmp_path / "m.pt"
    os.mkfifo(fifo)
    monkeypatch.setattr(Path, "is_file", lambda self: True)  # as if it was a file when checked
    with pytest.raises(ModelFileError, match="not a regular file"):
        read_torch_file(fifo)


@pytest.mark.parametrize("where", ["system info", "storage keys"])
def test_a_forbidden_global_in_any_of_the_five_pickles_is_refused_unrun(where, tmp_path, cli):
    # torch unpickles the system info and the keys too, with the same weights-only unpickler
    ran = tmp_path / "ran"
    call = _Call(os.system, f"touch {ran}")
    if where == "system info":
        bad = write_legacy(tmp_path / "bad.pkl", {}, sys_info=call)
    else:
        bad = write_legacy(tmp_path / "bad.pkl", {}, keys=call)
    code, _, err = cli("model", "import-original", bad, tmp_path / "out.pt")
    assert code == 2 and f"empathic: error: {bad}: " in err, err
    with pytest.raises(pickle.UnpicklingError, match=r"posix\.system"):
        torch.load(bad, weights_only=True)
    assert not ran.exists() and not (tmp_path / "out.pt").exists()
