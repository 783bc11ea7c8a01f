"""The reaction mapping: a network from a window of facial features to reward-class probabilities.

Architecture of the thesis (appendix A.3.3), every size configurable; the defaults are its best
configuration::

    FAU window (W x 35), flattened frame-major -> clamp(x, 0, 1) - 0.5 -> Linear(35W, 64) --+
    head window (W x 54), flattened frame-major --------------------> Linear(54W, 32) --+--+
    concatenate (96) -> [Linear -> BatchNorm1d -> LeakyReLU(0.01) -> Dropout(0.63)] x widths
    (128, 128, 64, 8) -> Linear(8, 3) logits for the classes -5, -1, +6.
    auxiliary head: Linear(128, 10W) on the output of the first BatchNorm (gesture annotations)

Layer names and indices follow the original code, so its state dicts load unchanged.

A model file holds the weights together with the feature configuration they were trained on
and the training metadata; :meth:`MappingModel.predict` refuses windows made with another
feature configuration, so a model can never be applied to features it was not trained on.
A model may hold several networks (an ensemble of training runs: the mean of their
probabilities is its prediction) and a temperature that scales its log-probabilities
(fitted by :mod:`reaction.training` with :mod:`reaction.calibration`; 1.0 leaves them as is).
"""

from __future__ import annotations

import io
import json
import math
import os
import pickle
import pickletools
import re
import stat
import zipfile
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import torch
from torch import nn

from reaction.configs import ConfigError, check_fields, config_from_dict
from reaction.features import N_FAU, FeatureConfig, Window
from reaction.fileio import refuse_non_regular, write_atomically

MODEL_FORMAT = "empathic-mapping/1"
N_CLASSES = 3
N_AUX = 10
# The thesis's largest search point has ~0.6 M parameters; 10 M (40 MB of float32, four times
# that while training with Adam) is far beyond any sensible mapping and far below what would
# exhaust a machine's memory. A config asking for more is refused before anything is allocated.
MAX_PARAMETERS = 10_000_000
# A model file's uncompressed content may hold little more than those weights; a zip that
# inflates beyond this (read from its central directory), or a legacy file larger than this,
# is refused before torch reads it.
MAX_MODEL_BYTES = 128 * 1024 * 1024
# A legacy torch file (torch < 1.6) opens with these two pickles (torch.serialization's
# MAGIC_NUMBER and PROTOCOL_VERSION): fixed by the files already written, whatever torch does.
_LEGACY_MAGIC = 0x1950A86A20F9469CFC6C
_LEGACY_VERSION = 1001
DEFAULT_MODEL_NAME = "default"  # names the packaged model wherever a model file is asked for
# Ranges of the settings that scale values on the way through the network. Finite values far
# outside them overflow float32 to inf/NaN in predict (head_scale 1e308, leaky_slope 1e30,
# temperature 1e-308); training fits temperatures in [0.05, 20] (reaction.calibration).
TEMPERATURE_RANGE = (1e-3, 1e3)
MAX_HEAD_SCALE = 1e6  # the thesis uses 10
LEAKY_SLOPE_RANGE = (0.0, 1.0)  # the thesis uses 0.01


class ModelFileError(ValueError):
    """A model file that cannot be used: ``str`` is ``"<file>: <why>"``."""


class DeviceError(ValueError):
    """A torch device that does not exist on this machine: ``str`` is ``"--device X: <why>"``."""


class FeatureMismatchError(ValueError):
    """Features made with a configuration the model was not trained on."""


class PredictionError(ModelFileError):
    """A model whose output is not finite on finite windows: ``str`` names its file."""


class NonFiniteWindowsError(ValueError):
    """Windows holding NaN or infinity were given to :meth:`MappingModel.predict`."""


@dataclass(frozen=True)
class MappingConfig:
    """Sizes of the network. ``embed_fau=0`` or ``embed_head=0`` drops that input (ablations);
    ``aux_per_frame=0`` drops the auxiliary head."""

    window: int = 13
    n_fau: int = N_FAU
    n_head: int = 54
    embed_fau: int = 64
    embed_head: int = 32
    hidden: tuple[int, ...] = (128, 128, 64, 8)
    dropout: float = 0.63
    leaky_slope: float = 0.01
    aux_per_frame: int = N_AUX

    def __post_init__(self) -> None:
        check_fields(self, "mapping config")
        if self.window < 1 or not self.hidden or min(self.hidden) < 1:
            raise ConfigError("window and every hidden width must be >= 1")
        if self.n_fau < 1 or self.n_head < 1 or self.aux_per_frame < 0:
            raise ConfigError("n_fau and n_head must be >= 1 and aux_per_frame >= 0")
        if self.embed_fau < 0 or self.embed_head < 0 or self.embed_fau + self.embed_head == 0:
            raise ConfigError("at least one of embed_fau, embed_head must be > 0")
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigError(f"dropout must be in [0, 1), got {self.dropout}")
        lo, hi = LEAKY_SLOPE_RANGE
        if not lo <= self.leaky_slope <= hi:
            raise ConfigError(f"leaky_slope must be in [{lo:g}, {hi:g}], got {self.leaky_slope}")
        n = self.n_parameters
        if n > MAX_PARAMETERS:
            raise ConfigError(
                f"the network would have {n:,} parameters ({4 * n / 2**30:.1f} GiB of weights);"
                f" at most {MAX_PARAMETERS:,} are allowed"
            )

    @property
    def n_parameters(self) -> int:
        """The parameter count of :class:`ReactionMapping` with these sizes (computed, not
        allocated: checked before any tensor exists)."""
        n = 0
        if self.embed_fau:
            n += (self.n_fau * self.window + 1) * self.embed_fau
        if self.embed_head:
            n += (self.n_head * self.window + 1) * self.embed_head
        width = self.embed_fau + self.embed_head
        for h in self.hidden:
            n += (width + 1) * h + 2 * h  # Linear, then BatchNorm's weight and bias
            width = h
        n += (width + 1) * N_CLASSES
        if self.aux_per_frame:
            n += (self.hidden[0] + 1) * self.aux_per_frame * self.window
        return n

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> MappingConfig:
        return config_from_dict(cls, data, "mapping config")


class ReactionMapping(nn.Module):
    def __init__(self, config: MappingConfig | None = None) -> None:
        super().__init__()
        self.config = c = config or MappingConfig()
        if c.embed_fau:
            self.facs_input = nn.Linear(c.n_fau * c.window, c.embed_fau)
        if c.embed_head:
            self.pose_input = nn.Linear(c.n_head * c.window, c.embed_head)
        layers: list[nn.Module] = []
        width = c.embed_fau + c.embed_head
        for h in c.hidden:
            layers += [
                nn.Linear(width, h),
                nn.BatchNorm1d(h),
                nn.LeakyReLU(c.leaky_slope),
                nn.Dropout(c.dropout),
            ]
            width = h
        self.hidden = nn.Sequential(*layers)
        self.out = nn.Linear(width, N_CLASSES)
        if c.aux_per_frame:
            self.fc_rec = nn.Linear(c.hidden[0], c.aux_per_frame * c.window)

    def forward(
        self, fau: torch.Tensor, head: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(B, W, 35) and (B, W, 54) (or already flattened) -> logits (B, 3), aux (B, 10W)."""
        b = fau.shape[0]
        parts = []
        if self.config.embed_fau:
            parts.append(self.facs_input(fau.reshape(b, -1).clamp(0.0, 1.0) - 0.5))
        if self.config.embed_head:
            parts.append(self.pose_input(head.reshape(b, -1)))
        x = torch.cat(parts, dim=1)
        aux = None
        for i, layer in enumerate(self.hidden):
            x = layer(x)
            if i == 1 and self.config.aux_per_frame:
                aux = self.fc_rec(x)  # the thesis's aux head reads the first BatchNorm
        return self.out(x), aux


def mapping_loss(
    logits: torch.Tensor,
    labels: torch.Tensor,
    aux: torch.Tensor | None = None,
    aux_target: torch.Tensor | None = None,
    lambda1: float = 2.0,
    lambda2: float = 1.0,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The thesis's three-part loss (4.2): cross-entropy over the 3 classes, plus lambda1 times
    the binary cross-entropy of negative vs positive with logits [logsumexp(z_-5, z_-1), z_+6],
    plus lambda2 times the squared error of the auxiliary head."""
    ce = nn.functional.cross_entropy(logits, labels)
    binary = torch.stack([torch.logsumexp(logits[:, :2], dim=1), logits[:, 2]], dim=1)
    bce = nn.functional.cross_entropy(binary, (labels == 2).long())
    total = ce + lambda1 * bce
    # detached tensors, not floats: reading a value back costs a sync the training loop skips
    parts = {"ce": ce.detach(), "bce": bce.detach()}
    if aux is not None and aux_target is not None and lambda2:
        mse = nn.functional.mse_loss(aux, aux_target.reshape(aux.shape))
        total = total + lambda2 * mse
        parts["aux"] = mse.detach()
    parts["total"] = total.detach()
    return total, parts


def pick_device(device: str = "auto") -> torch.device:
    """'auto' takes a CUDA device when one is present, else the CPU; 'cpu', 'cuda' and
    'cuda:N' must exist (:class:`DeviceError` otherwise, before any work)."""
    name = str(device).strip().lower()
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cpu":
        return torch.device("cpu")
    if name == "cuda" or (name.startswith("cuda:") and name[5:].isdigit()):
        if not torch.cuda.is_available():
            why = "this torch is a CPU build" if torch.version.cuda is None else "no GPU found"
            raise DeviceError(f"--device {device}: CUDA is not available ({why}); use cpu")
        index = int(name[5:]) if ":" in name else 0
        if index >= torch.cuda.device_count():
            raise DeviceError(
                f"--device {device}: there are {torch.cuda.device_count()} CUDA device(s)"
            )
        return torch.device(name)
    raise DeviceError(f"--device {device}: not a device (use auto, cpu or cuda[:N])")


def _short(e: BaseException, limit: int = 160) -> str:
    """An exception's message, first line only, cut at a word boundary when long."""
    text = (str(e).strip().splitlines() or [""])[0]
    if len(text) > limit:
        text = text[:limit].rsplit(" ", 1)[0] + " ..."
    return f"{type(e).__name__}: {text}" if text else type(e).__name__


# Reading what a pickle would do without running it (pickletools), to refuse what torch's
# weights-only unpickler would let allocate unbounded memory before the loader sees it.


@dataclass(frozen=True)
class _Global:
    """A global a pickle names (GLOBAL ``module name``)."""

    module: str
    name: str


_MARK = object()  # a pickle's MARK on the scan's stack
_ANY = object()  # a value the scan does not follow: a dict, a tensor, what a call returns
_ENCODED = object()  # what _codecs.encode returns: bytes from the pickle's data (protocol 2)
_PUSHES_ARG = {
    "INT", "BININT", "BININT1", "BININT2", "LONG", "LONG1", "LONG4", "FLOAT", "BINFLOAT",
    "STRING", "BINSTRING", "SHORT_BINSTRING", "BINBYTES", "SHORT_BINBYTES", "BINBYTES8",
    "BYTEARRAY8", "UNICODE", "BINUNICODE", "SHORT_BINUNICODE", "BINUNICODE8", "NONE",
}  # fmt: skip
_CONSTANTS = {"NEWTRUE": True, "NEWFALSE": False, "EMPTY_TUPLE": ()}
_TENSOR_MODULES = ("torch", "torch.cuda", "torch.sparse", "torch.cuda.sparse")


class _SizedAllocation(Exception):
    """A call in a pickle that asks for memory by a number it declares, not by data it holds."""


def _allocates(func: Any, args: Any) -> str | None:
    """What ``func(*args)`` would allocate by a declared size, or None. torch's weights-only
    allow-list lets ``bytearray(N)`` (N zeroed bytes) and the tensor constructors
    (``torch.FloatTensor(N, M)``) through, from a file of a few bytes; torch.save writes
    neither (a bytearray is pickled from its data, a tensor from its storage)."""
    if not isinstance(func, _Global):
        return None  # not a global: the unpickler refuses to call it
    if (func.module, func.name) == ("torch._tensor", "_rebuild_from_type_v2"):
        ok = isinstance(args, tuple) and len(args) > 2  # it calls args[0](*args[2])
        return _allocates(args[0], args[2]) if ok else None
    if func.module in ("builtins", "__builtin__") and func.name == "bytearray":
        from_data = isinstance(args, tuple) and (
            not args or args[0] is _ENCODED or isinstance(args[0], str | bytes)
        )
        return None if from_data else "bytearray(N)"
    if func.module in _TENSOR_MODULES and func.name.endswith("Tensor"):
        return f"{func.module}.{func.name}(...)"
    return None


def _scan_pickle(f: io.BytesIO) -> tuple[Any, list[Any]]:
    """Walk the pickle at ``f``'s position to its STOP, running none of it: its value where
    that is a literal (a number, string, None, or a tuple or list of them; else ``_ANY``) and
    the persistent ids it loads.

    ValueError for a malformed pickle, :class:`_SizedAllocation` for a call that would
    allocate by a declared size. One stack holds the marks too: an opcode that would take a
    mark for an item is malformed, as it is to torch's unpickler (which keeps marks apart)."""
    stack: list[Any] = []
    memo: dict[int, Any] = {}
    pids: list[Any] = []

    def pop() -> Any:
        if not stack or stack[-1] is _MARK:
            raise ValueError("the pickle's stack underflows")
        return stack.pop()

    def pop_mark() -> list[Any]:
        for i in range(len(stack) - 1, -1, -1):
            if stack[i] is _MARK:
                items = stack[i + 1 :]
                del stack[i:]
                return items
        raise ValueError("the pickle has no MARK where one is needed")

    for op, arg, _ in pickletools.genops(f):
        name = op.name
        if name in _PUSHES_ARG:
            stack.append(arg)
        elif name in _CONSTANTS:
            stack.append(_CONSTANTS[name])
        elif name == "MARK":
            stack.append(_MARK)
        elif name == "TUPLE":
            stack.append(tuple(pop_mark()))
        elif name in ("TUPLE1", "TUPLE2", "TUPLE3"):
            items = [pop() for _ in range(int(name[-1]))]
            stack.append(tuple(reversed(items)))
        elif name == "EMPTY_LIST":
            stack.append([])
        elif name in ("APPEND", "APPENDS"):
            items = [pop()] if name == "APPEND" else pop_mark()
            target = pop()
            if isinstance(target, list):
                target.extend(items)  # in place: the memo holds the same list
            stack.append(target)
        elif name in ("PUT", "BINPUT", "LONG_BINPUT", "MEMOIZE"):
            if not stack or stack[-1] is _MARK:
                raise ValueError("the pickle memoizes a MARK or nothing")
            memo[len(memo) if name == "MEMOIZE" else arg] = stack[-1]
        elif name in ("GET", "BINGET", "LONG_BINGET"):
            if arg not in memo:
                raise ValueError(f"the pickle reads memo {arg} before writing it")
            stack.append(memo[arg])
        elif name == "GLOBAL":
            module, _, attr = arg.partition(" ")
            stack.append(_Global(module, attr))
        elif name in ("REDUCE", "NEWOBJ"):
            args, func = pop(), pop()
            what = _allocates(func, args)
            if what:
                raise _SizedAllocation(what)
            stack.append(_ENCODED if func == _Global("_codecs", "encode") else _ANY)
        elif name in ("BINPERSID", "PERSID"):
            pids.append(pop() if name == "BINPERSID" else arg)
            stack.append(_ANY)
        elif name == "STOP":
            return pop(), pids
        else:  # any other opcode: its stack effect as pickletools documents it
            before = op.stack_before
            if pickletools.markobject in before:
                pop_mark()
                before = before[: before.index(pickletools.markobject)]
            for _ in before:
                pop()
            stack.extend(_ANY for _ in op.stack_after)
    raise ValueError("the pickle ends before its STOP")


def _legacy_storage_bytes(pids: list[Any]) -> dict[Any, int]:
    """The bytes each storage of a legacy torch file takes, by key, from the persistent ids of
    its pickle: ``("storage", type, key, location, numel, view)``, as torch < 1.6 wrote them.
    torch allocates a key's storage at its first id, before reading any of it."""
    sizes: dict[Any, int] = {}
    for pid in pids:
        ok = isinstance(pid, tuple) and len(pid) == 6 and pid[0] in ("storage", b"storage")
        storage_type, key, numel = (pid[1], pid[2], pid[4]) if ok else (None, None, None)
        if not (
            isinstance(storage_type, _Global)
            and isinstance(key, str | bytes)
            and isinstance(numel, int)
            and not isinstance(numel, bool)
            and numel >= 0
        ):
            raise ValueError("a storage reference that torch.save does not write")
        try:
            itemsize = torch.serialization.StorageType(storage_type.name).dtype.itemsize
        except (KeyError, AttributeError):
            raise ValueError(f"a storage of unknown type {storage_type.name!r}") from None
        sizes.setdefault(key, numel * itemsize)
    return sizes


def _legacy_magic(head: bytes) -> Any:
    """The value of the first pickle in ``head`` (a legacy torch file opens with a magic
    number), or None when it is not a pickle of a literal."""
    try:
        value, _ = _scan_pickle(io.BytesIO(head))
    except (ValueError, _SizedAllocation):
        return None
    return None if value is _ANY else value


def _sized_allocation(path: Path, what: str, e: _SizedAllocation) -> ModelFileError:
    return ModelFileError(
        f"{path}: the {what} asks for memory by size ({e}), which torch.save never writes;"
        " refusing to load it"
    )


def _read_legacy(path: Path, what: str, f: BinaryIO) -> bytes:
    """The bytes of the legacy torch file (torch < 1.6) open as ``f``, checked before torch
    reads them: five pickles (magic number, format version, system info, the object, its
    storage keys), then each storage as its element count (8 bytes) and raw bytes. torch
    allocates every storage the object declares before reading any data, so a file of a few
    bytes could ask for gigabytes: the storages must fit in what the file holds, and the file
    in ``MAX_MODEL_BYTES`` (a larger one is refused unread)."""
    f.seek(0)
    size = os.fstat(f.fileno()).st_size
    data = f.read(MAX_MODEL_BYTES + 1) if size <= MAX_MODEL_BYTES else b""
    if size > MAX_MODEL_BYTES or len(data) > MAX_MODEL_BYTES:  # or it grew while read
        raise ModelFileError(
            f"{path}: the {what} holds {max(size, len(data)):,} bytes (at most"
            f" {MAX_MODEL_BYTES:,}); refusing to load it"
        )
    stream = io.BytesIO(data)
    try:
        _scan_pickle(stream)  # the magic number, read by the caller
        version, _ = _scan_pickle(stream)
        if version != _LEGACY_VERSION:
            raise ModelFileError(
                f"{path}: a legacy {what} of an unknown format version (torch wrote"
                f" {_LEGACY_VERSION})"
            )
        _scan_pickle(stream)  # system info
        _, pids = _scan_pickle(stream)
        keys, _ = _scan_pickle(stream)
        sizes = _legacy_storage_bytes(pids)
        if not isinstance(keys, list) or not all(isinstance(k, str | bytes) for k in keys):
            raise ValueError("its storage keys are not a list of strings")
        if sizes.keys() - set(keys):  # torch would leave it uninitialised: stale memory
            raise ValueError("a storage without data")
        if set(keys) - sizes.keys():
            raise ValueError("data for a storage that is never declared")
    except ModelFileError:
        raise
    except _SizedAllocation as e:
        raise _sized_allocation(path, what, e) from None
    except ValueError as e:  # pickletools' and ours: a truncated or malformed pickle
        raise ModelFileError(f"{path}: a corrupt {what} ({_short(e)})") from None
    declared = sum(8 + sizes[k] for k in keys)  # torch reads them in the keys' order
    held = len(data) - stream.tell()
    if declared > held:
        raise ModelFileError(
            f"{path}: the {what} declares {declared:,} bytes of weights but holds {held:,}"
            " (truncated, or crafted); refusing to load it"
        )
    return data


def _check_zip(path: Path, what: str, f: BinaryIO) -> None:
    """Refuse a torch zip file before torch reads it: entries inflating to more than
    ``MAX_MODEL_BYTES`` (read from the central directory: a small zip can decompress to
    gigabytes), and pickles asking for memory by size."""
    with zipfile.ZipFile(f) as archive:
        infos = archive.infolist()
        total = sum(info.file_size for info in infos)
        if total > MAX_MODEL_BYTES:
            raise ModelFileError(
                f"{path}: the {what} inflates to {total:,} bytes (at most {MAX_MODEL_BYTES:,});"
                " refusing to load it"
            )
        for info in infos:  # every pickle torch may read, a name given twice included
            if info.filename.endswith(".pkl"):
                try:
                    _scan_pickle(io.BytesIO(archive.read(info)))
                except ValueError:
                    pass  # malformed: torch's unpickler stops there too, and says why
                except _SizedAllocation as e:
                    raise _sized_allocation(path, what, e) from None


def _open_regular(path: Path, what: str) -> BinaryIO:
    """``path`` opened for reading; a FIFO, socket or device is refused unread (O_NONBLOCK:
    opening a FIFO put there after a check of the path does not wait for a writer)."""
    f = os.fdopen(os.open(path, os.O_RDONLY | os.O_NONBLOCK), "rb")
    if not stat.S_ISREG(os.fstat(f.fileno()).st_mode):
        f.close()
        raise ModelFileError(f"{path}: the {what} is not a regular file (a FIFO, socket or device)")
    return f


def read_torch_file(path: str | Path, what: str = "model file") -> Any:
    """The content of a file torch.save wrote, loaded with ``weights_only`` (no code runs):
    a zip archive (torch >= 1.6) or a legacy file (torch < 1.6, as the original EMPATHIC code
    saved its weights).

    Refused with :class:`ModelFileError`, before torch allocates anything: a missing file, a
    folder, a FIFO, socket or device, a file in neither format, a corrupt one, a zip whose
    entries inflate to more than ``MAX_MODEL_BYTES``, a legacy file larger than that or
    declaring more storage than it holds, and a pickle that asks for memory by size
    (``bytearray(N)``, ``torch.FloatTensor(N)``: torch's weights-only allow-list lets both
    through). torch refuses a global off that allow-list (``os.system``, ...) unrun; once
    loaded, a tensor without plain CPU data (meta, sparse, nested) is refused too."""
    path = Path(path)
    if not path.exists():
        raise ModelFileError(f"{path}: no such {what}")
    if path.is_dir():
        raise ModelFileError(f"{path}: the {what} is a folder, not a file")
    if not path.is_file():  # opening a FIFO blocks until a writer comes, maybe forever
        raise ModelFileError(f"{path}: the {what} is not a regular file (a FIFO, socket or device)")
    try:
        f = _open_regular(path, what)
    except OSError as e:
        raise ModelFileError(f"{path}: cannot read the {what}: {e.strerror or e}") from None
    with f:
        try:
            head = f.read(64)  # holds the legacy magic number's pickle (15 bytes)
            magic = _legacy_magic(head)
            if magic == _LEGACY_MAGIC:  # what was checked is what torch reads
                source: BinaryIO = io.BytesIO(_read_legacy(path, what, f))
            elif zipfile.is_zipfile(f):
                _check_zip(path, what, f)
                f.seek(0)
                source = f
            elif isinstance(magic, int):
                raise ModelFileError(
                    f"{path}: not a {what} (a pickle without torch's magic number: corrupt, or"
                    " not saved by torch.save)"
                )
            else:
                raise ModelFileError(
                    f"{path}: not a {what} (not a torch zip archive, nor a legacy torch file:"
                    " saved by torch.save?)"
                )
        except ModelFileError:
            raise
        except OSError as e:
            raise ModelFileError(f"{path}: cannot read the {what}: {e.strerror or e}") from None
        except Exception as e:  # zipfile raises BadZipFile, ValueError, ... on a corrupt file
            raise ModelFileError(f"{path}: a corrupt {what} ({_short(e)})") from None
        try:
            content = torch.load(source, map_location="cpu", weights_only=True)
        except pickle.UnpicklingError as e:
            raise _refused_pickle(path, what, e) from None
        except Exception as e:  # torch raises many kinds for a corrupt or foreign file
            raise ModelFileError(f"{path}: not a readable {what} ({_short(e)})") from None
    odd = _odd_tensor(content)
    if odd:
        raise ModelFileError(f"{path}: the {what} holds a {odd} tensor, not plain weights")
    return content


def _odd_tensor(content: Any) -> str | None:
    """The kind of the first tensor in ``content`` that holds no plain CPU data (meta, sparse,
    nested: weights-only loading makes them, and every reader of weights fails on them), or
    None. Walked without recursion: a pickle may nest a million lists deep."""
    todo, seen = [content], set()
    while todo:
        item = todo.pop()
        if id(item) in seen:
            continue
        seen.add(id(item))
        if isinstance(item, torch.Tensor):
            if item.is_meta:
                return "meta (data-less)"
            if item.is_nested:
                return "nested"
            if item.layout != torch.strided:
                return str(item.layout).removeprefix("torch.").replace("_", " ")
        elif isinstance(item, dict):
            todo.extend(item.keys())
            todo.extend(item.values())
        elif isinstance(item, list | tuple | set | frozenset):
            todo.extend(item)
    return None


def _refused_pickle(path: Path, what: str, e: pickle.UnpicklingError) -> ModelFileError:
    """The error for a pickle torch's weights-only unpickler refused: its reason, without the
    advice around it to load the file unsafely."""
    lines = [line.strip() for line in str(e).splitlines() if line.strip()]
    if len(lines) > 1 and lines[-1].startswith("Check the documentation"):
        lines.pop()  # torch's pointer to its docs follows the reason
    reason = lines[-1].split("WeightsUnpickler error: ")[-1] if lines else ""
    found = re.search(r"GLOBAL (\S+)", reason)
    if found:
        return ModelFileError(
            f"{path}: the {what}'s pickle names {found[1]}, which weights-only loading refuses"
            " (code or an object, not weights); nothing was run"
        )
    return ModelFileError(
        f"{path}: not a readable {what} (weights-only loading refused it:"
        f" {_short(pickle.UnpicklingError(reason))})"
    )


def _not_float(state: dict[str, Any]) -> list[str]:
    """Names of the weights that are not floating point (load_state_dict would silently cast
    them); BatchNorm's ``num_batches_tracked`` is an integer counter."""
    return [
        k
        for k, v in state.items()
        if not k.endswith("num_batches_tracked") and not v.is_floating_point()
    ]


def _finite(state: dict[str, torch.Tensor]) -> list[str]:
    """Names of the floating-point tensors holding NaN or infinity."""
    return [
        k for k, v in state.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())
    ]


def _atomic_save(payload: Any, path: Path) -> None:
    """torch.save, written atomically (``reaction.fileio.write_atomically``). Never renames
    over a symlink, FIFO, device or folder; a failure leaves no temporary."""
    try:
        refuse_non_regular(path)
    except FileExistsError:
        raise ModelFileError(
            f"{path}: not a regular file (a link, folder, FIFO or device)"
        ) from None
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    write_atomically(path, buffer.getvalue())


def _check_temperature(value: Any) -> float:
    """A temperature as a float, or ValueError: a number in ``TEMPERATURE_RANGE`` (a bool is
    not a number)."""
    ok = isinstance(value, int | float) and not isinstance(value, bool)
    lo, hi = TEMPERATURE_RANGE
    if not ok or not math.isfinite(value) or not lo <= value <= hi:
        raise ValueError(
            f"'temperature' must be a finite number > 0 (in [{lo:g}, {hi:g}]), got {value!r}"
        )
    return float(value)


def _is_int(value: Any, low: int = 0) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= low


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _part_problem(rows: Any, what: str) -> str | None:
    if not isinstance(rows, list):
        return f"'split'.{what!r} is not a list of parts"
    for row in rows:
        ok = (
            isinstance(row, list)
            and len(row) == 3
            and all(isinstance(v, str) for v in row[:2])
            and row[2] in (None, "first", "second")
        )
        if not ok:
            return f"'split'.{what!r} holds {row!r}, not [participant, episode, half]"
    return None


def metadata_problem(meta: dict[str, Any]) -> str | None:
    """Why a model file's metadata cannot be read (None if it can): the fields that the
    commands read back (the training history and its best epoch, the split, the training
    settings, the dataset record) must have the shapes ``empathic train`` writes. Other keys
    are free. Checked once, at load, so no reader has to distrust them."""
    history = meta.get("history")
    if history is not None:
        if not isinstance(history, list):
            return "'history' is not a list of epochs"
        for i, entry in enumerate(history):
            if not isinstance(entry, dict) or not _is_int(entry.get("epoch")):
                return f"'history'[{i}] is not an epoch (an object with an integer 'epoch')"
            for key in ("train_loss", "test_ce", "early_stopping_ce"):
                if key in entry and not _is_number(entry[key]):
                    return f"'history'[{i}].{key!r} is not a number: {entry[key]!r}"
    if "best_epoch" in meta and not _is_int(meta["best_epoch"]):
        return f"'best_epoch' must be an integer >= 0, got {meta['best_epoch']!r}"
    if "split_seed" in meta and not _is_int(meta["split_seed"]):
        return f"'split_seed' must be an integer >= 0, got {meta['split_seed']!r}"
    for key in ("train_config", "params", "dataset", "split", "split_file"):
        if key in meta and not isinstance(meta[key], dict):
            return f"{key!r} is not an object: {type(meta[key]).__name__}"
    split = meta.get("split", {})
    for what in ("train", "test"):
        if what in split:
            bad = _part_problem(split[what], what)
            if bad:
                return bad
    holdout = split.get("holdout", {})
    if not isinstance(holdout, dict) or not all(
        isinstance(k, str) and isinstance(v, str) for k, v in holdout.items()
    ):
        return "'split'.'holdout' is not an object of participant -> episode names"
    dataset = meta.get("dataset", {})
    if dataset.get("fingerprint") is not None and not isinstance(dataset["fingerprint"], str):
        return "'dataset'.'fingerprint' is not a string"
    prints = dataset.get("participant_fingerprints")
    if prints is not None and not (
        isinstance(prints, dict)
        and all(isinstance(k, str) and isinstance(v, str) for k, v in prints.items())
    ):
        return "'dataset'.'participant_fingerprints' is not a map of participant ids to prints"
    return None


@dataclass
class MappingModel:
    """A trained mapping with everything needed to apply it correctly.

    ``members`` holds the networks of an ensemble (one or more, the same sizes);
    ``network`` is its first member, so code that wants one network keeps working. An empty
    ``members`` means ``[network]``. ``temperature`` scales the log-probabilities before they
    leave :meth:`predict` (1.0: none)."""

    network: ReactionMapping
    features: FeatureConfig
    metadata: dict[str, Any] = field(default_factory=dict)
    temperature: float = 1.0
    members: list[ReactionMapping] = field(default_factory=list)
    source: Path | None = field(default=None, compare=False)  # the file it was loaded from

    def __post_init__(self) -> None:
        self.temperature = _check_temperature(self.temperature)
        if not self.members:
            self.members = [self.network]
        elif self.members[0] is not self.network:
            raise ValueError("the first ensemble member must be the model's network")
        if any(m.config != self.network.config for m in self.members):
            raise ValueError("every ensemble member must have the same sizes")
        total = self.network.config.n_parameters * len(self.members)
        if total > MAX_PARAMETERS:
            raise ValueError(
                f"{len(self.members)} members of {self.network.config.n_parameters:,} parameters"
                f" each: {total:,} in all, at most {MAX_PARAMETERS:,} are allowed"
            )
        if self.features.window != self.network.config.window:
            raise ValueError(
                f"the feature window ({self.features.window} frames: k={self.features.k},"
                f" l={self.features.l}) does not fit the network's ({self.network.config.window})"
            )

    @classmethod
    def ensemble(
        cls,
        members: list[ReactionMapping],
        features: FeatureConfig,
        metadata: dict[str, Any] | None = None,
        temperature: float = 1.0,
    ) -> MappingModel:
        """A model whose predictions are the mean of ``members``' probabilities."""
        if not members:
            raise ValueError("an ensemble needs at least one member")
        return cls(members[0], features, dict(metadata or {}), temperature, list(members))

    @property
    def config(self) -> MappingConfig:
        return self.network.config

    def check_features(self, config: FeatureConfig) -> None:
        if config != self.features:
            diff = {
                f.name: (getattr(config, f.name), getattr(self.features, f.name))
                for f in fields(FeatureConfig)
                if getattr(config, f.name) != getattr(self.features, f.name)
            }
            detail = ", ".join(f"{k}: got {a!r}, model expects {b!r}" for k, (a, b) in diff.items())
            raise FeatureMismatchError(f"features do not match the model's ({detail})")

    @torch.inference_mode()
    def predict(
        self, fau: np.ndarray, head: np.ndarray, feature_config: FeatureConfig
    ) -> np.ndarray:
        """Class probabilities (B, 3) for windows (B, W, 35) and (B, W, 54).

        One network: softmax(logits / T). An ensemble: the mean of its members'
        probabilities q, then softmax(log q / T), the same rule at one member; the temperature
        is fitted on exactly that (reaction.training). T == 1 skips the division, so an
        uncalibrated model gives the plain softmax bit for bit."""
        self.check_features(feature_config)
        device = next(self.network.parameters()).device
        f = torch.as_tensor(np.asarray(fau, dtype=np.float32), device=device)
        h = torch.as_tensor(np.asarray(head, dtype=np.float32), device=device)
        if f.ndim == 2:
            f, h = f[None], h[None]
        t = self.temperature
        if len(self.members) == 1:
            self.network.eval()
            logits, _ = self.network(f, h)
            if t != 1.0:
                logits = logits / t
            probs = torch.softmax(logits, dim=1).cpu().numpy().astype(np.float64)
        else:
            total = None
            for net in self.members:
                net.eval()
                logits, _ = net(f, h)
                p = torch.softmax(logits.double(), dim=1)
                total = p if total is None else total + p
            probs = total / len(self.members)
            if t != 1.0:
                probs = torch.softmax(torch.log(probs.clamp_min(1e-300)) / t, dim=1)
            probs = probs.cpu().numpy()
        if not np.isfinite(probs).all():
            self._refuse_non_finite(f, h)
        return probs

    def _refuse_non_finite(self, fau: torch.Tensor, head: torch.Tensor) -> None:
        """Say who is to blame for a NaN or infinite prediction: the windows, or the model."""
        if not (bool(torch.isfinite(fau).all()) and bool(torch.isfinite(head).all())):
            raise NonFiniteWindowsError("the windows hold NaN or infinite feature values")
        where = self.source if self.source is not None else "the model"
        raise PredictionError(
            f"{where}: predicts NaN or infinite probabilities on finite windows (its weights"
            " or settings overflow)"
        )

    def predict_window(self, window: Window, feature_config: FeatureConfig) -> np.ndarray:
        return self.predict(window.fau[None], window.head[None], feature_config)[0]

    def n_parameters(self) -> int:
        """Parameters of all members together."""
        return sum(count_parameters(m) for m in self.members)

    # --- files ---

    def save(self, path: str | Path) -> None:
        """Write the model file atomically; refuses non-finite weights (a diverged training
        must never leave a model that predicts NaN).

        One network is stored as ``state_dict`` (the format every earlier version wrote), an
        ensemble as ``members``, a list of state dicts; ``temperature`` is always written."""
        path = Path(path)
        states = []
        for i, net in enumerate(self.members):
            state = {k: v.detach().cpu() for k, v in net.state_dict().items()}
            bad = _finite(state)
            if bad:
                which = f"member {i}: " if len(self.members) > 1 else ""
                raise ModelFileError(
                    f"{path}: refusing to save a model with non-finite weights"
                    f" ({which}{', '.join(bad[:3])})"
                )
            states.append(state)
        payload = {
            "format": MODEL_FORMAT,
            "mapping_config": self.config.to_dict(),
            "feature_config": self.features.to_dict(),
            # plain JSON types only: what weights_only loading accepts, and readable anywhere
            "metadata": json.loads(json.dumps(self.metadata, default=str)),
            "temperature": float(self.temperature),
        }
        if len(states) == 1:
            payload["state_dict"] = states[0]
        else:
            payload["members"] = states
        _atomic_save(payload, path)

    @classmethod
    def load(cls, path: str | Path, device: str = "cpu") -> MappingModel:
        path = Path(path)
        payload = read_torch_file(path)
        if not isinstance(payload, dict) or payload.get("format") != MODEL_FORMAT:
            hint = ""
            if isinstance(payload, dict) and "facs_input.weight" in payload:
                hint = " (it looks like an original EMPATHIC state dict: use"
                hint += " 'empathic model import-original')"
            raise ModelFileError(f"{path}: not an {MODEL_FORMAT} model file{hint}")
        meta = payload.get("metadata", {})
        if "members" in payload and "state_dict" in payload:
            raise ModelFileError(f"{path}: holds both 'state_dict' and 'members'; which is it?")
        if "members" in payload:
            states = payload["members"]
            if not isinstance(states, list) or not states:
                raise ModelFileError(f"{path}: 'members' is not a non-empty list of state dicts")
            key = "members"
        else:
            states, key = [payload.get("state_dict")], "state_dict"
        for i, state in enumerate(states):
            if not isinstance(state, dict) or not all(
                isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state.items()
            ):
                where = f"'members'[{i}]" if key == "members" else "'state_dict'"
                raise ModelFileError(f"{path}: {where} is not a dict of named tensors")
        if not isinstance(meta, dict):
            raise ModelFileError(f"{path}: 'metadata' is not a dict")
        bad_meta = metadata_problem(meta)
        if bad_meta:
            raise ModelFileError(f"{path}: metadata {bad_meta}")
        try:
            temperature = _check_temperature(payload.get("temperature", 1.0))
        except ValueError as e:
            raise ModelFileError(f"{path}: {e}") from None
        try:
            config = MappingConfig.from_dict(payload.get("mapping_config"))
            features = FeatureConfig.from_dict(payload.get("feature_config"))
        except (ConfigError, ValueError, TypeError) as e:
            raise ModelFileError(f"{path}: {e}") from None
        if abs(features.head_scale) > MAX_HEAD_SCALE:
            raise ModelFileError(
                f"{path}: feature config 'head_scale' must be in [-{MAX_HEAD_SCALE:g},"
                f" {MAX_HEAD_SCALE:g}], got {features.head_scale!r}"
            )
        total = config.n_parameters * len(states)
        if total > MAX_PARAMETERS:  # before any member is allocated
            raise ModelFileError(
                f"{path}: {len(states)} members of {config.n_parameters:,} parameters:"
                f" {total:,} in all, at most {MAX_PARAMETERS:,} are allowed"
            )
        for i, state in enumerate(states):
            which = f"member {i}: " if key == "members" else ""
            bad = _not_float(state)
            if bad:
                raise ModelFileError(f"{path}: integer weights ({which}{', '.join(bad[:3])})")
            bad = _finite(state)
            if bad:
                raise ModelFileError(f"{path}: non-finite weights ({which}{', '.join(bad[:3])})")
        members = []
        for i, state in enumerate(states):
            which = f"member {i}: " if key == "members" else ""
            try:
                network = ReactionMapping(config)
                network.load_state_dict(state)
            except (KeyError, ValueError, RuntimeError, TypeError) as e:
                raise ModelFileError(
                    f"{path}: inconsistent model file ({which}{_short(e, 200)})"
                ) from None
            members.append(network)
        try:
            model = cls.ensemble(members, features, dict(meta), temperature)
        except ValueError as e:
            raise ModelFileError(f"{path}: inconsistent model file ({_short(e, 200)})") from None
        target = pick_device(device)
        for network in members:
            network.to(target).eval()
        model.source = path
        return model


def import_original(
    state_dict: dict[str, torch.Tensor],
    k: int | None = None,
    l: int | None = None,
    dropout: float = 0.63,
) -> MappingModel:
    """A MappingModel from the original EMPATHIC code's state dict; sizes are read from it.

    The window is read from the input layer; its split into (k, l) is not in the file: the
    original used k=0, l=12 for 13 frames and k=4, l=18 for its 23-frame online model, and
    other widths need k and l given."""
    if not isinstance(state_dict, dict) or not all(
        isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state_dict.items()
    ):
        raise ModelFileError("not an original EMPATHIC state dict (not a dict of named tensors)")
    try:
        fau_w = state_dict["facs_input.weight"]
        head_w = state_dict["pose_input.weight"]
        out_w = state_dict["out.weight"]
    except KeyError as e:
        raise ModelFileError(f"not an original EMPATHIC state dict: no {e.args[0]!r}") from None
    for name, w in (("facs_input", fau_w), ("pose_input", head_w), ("out", out_w)):
        if w.ndim != 2 or min(w.shape) < 1:
            raise ModelFileError(f"{name}.weight has shape {tuple(w.shape)}, not a 2-d matrix")
    bad = _not_float(state_dict)
    if bad:
        raise ModelFileError(f"integer weights ({', '.join(bad[:3])})")
    bad = _finite(state_dict)
    if bad:
        raise ModelFileError(f"non-finite weights ({', '.join(bad[:3])})")
    if fau_w.shape[1] % N_FAU:
        raise ModelFileError(f"facs_input takes {fau_w.shape[1]} inputs, not a multiple of 35")
    window = fau_w.shape[1] // N_FAU
    n_head = head_w.shape[1] // window
    if n_head * window != head_w.shape[1]:
        raise ModelFileError(f"pose_input takes {head_w.shape[1]} inputs, not {window} frames")
    linear = sorted(
        int(key.split(".")[1]) for key in state_dict
        if key.startswith("hidden.") and key.endswith(".weight")
        and state_dict[key].ndim == 2
    )  # fmt: skip
    hidden = tuple(int(state_dict[f"hidden.{i}.weight"].shape[0]) for i in linear)
    if linear != [4 * j for j in range(len(linear))]:
        raise ModelFileError(f"unexpected hidden layer layout {linear} (expected 0, 4, 8, ...)")
    aux = 0
    if "fc_rec.weight" in state_dict:
        aux = int(state_dict["fc_rec.weight"].shape[0]) // window
    if out_w.shape[0] != N_CLASSES:
        raise ModelFileError(f"the output layer has {out_w.shape[0]} classes, expected 3")
    if k is None or l is None:
        known = {13: (0, 12), 23: (4, 18)}
        if window not in known:
            raise ModelFileError(
                f"a {window}-frame window: say how it splits around the event (k before, l"
                " after, k + 1 + l = window)"
            )
        k, l = known[window]
    if k + 1 + l != window:
        raise ModelFileError(f"k + 1 + l = {k + 1 + l}, but the weights take {window} frames")
    if not hidden:
        raise ModelFileError("no hidden layers ('hidden.0.weight' is missing)")
    try:
        config = MappingConfig(
            window=window, n_head=n_head, embed_fau=int(fau_w.shape[0]),
            embed_head=int(head_w.shape[0]), hidden=hidden, dropout=dropout, aux_per_frame=aux,
        )  # fmt: skip
        features = FeatureConfig(k=k, l=l)
    except ValueError as e:  # ConfigError included: sizes out of range or too many parameters
        raise ModelFileError(f"unusable sizes: {e}") from None
    network = ReactionMapping(config)
    try:
        network.load_state_dict(state_dict)
    except (RuntimeError, ValueError, TypeError) as e:
        raise ModelFileError(
            f"the state dict does not fit its own sizes ({_short(e, 200)})"
        ) from None
    network.eval()
    if features.n_head != n_head:
        raise ModelFileError(f"{n_head} head features per frame; ours are {features.n_head}")
    meta = {"origin": "original EMPATHIC weights (CoRL 2020 code)", "trained_on": "stage-1 study"}
    return MappingModel(network, features, meta)


def count_parameters(network: nn.Module) -> int:
    return sum(p.numel() for p in network.parameters())


def default_model_path() -> Path:
    """The mapping shipped with the package (trained on SIMULATED participants; rebuild it
    with ``empathic model build-default``)."""
    return Path(__file__).resolve().parent / "models" / "default.pt"


def is_default_name(path: str | Path | None) -> bool:
    """Whether ``path`` names the packaged model: None, or exactly ``default``."""
    return path is None or os.fspath(path) == DEFAULT_MODEL_NAME


def load_model(path: str | Path | None = None, device: str = "cpu") -> MappingModel:
    """A model file, or the shipped default when ``path`` is None or ``"default"``."""
    if is_default_name(path):
        path = default_model_path()
        if not path.is_file():
            raise ModelFileError(
                f"the default mapping is missing ({path}): rebuild it with"
                " 'empathic model build-default --out reaction/models/default.pt'"
            )
    return MappingModel.load(path, device)
