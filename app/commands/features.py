"""``empathic features``: the EMPATHIC features of an OpenFace CSV.

The file is streamed: read line by line with the OpenFace parser, each frame pushed through
:class:`~reaction.features.StreamingExtractor` (the same numbers as the batch path) and its
row written at once, so memory stays flat whatever the recording's length.
"""

from __future__ import annotations

import argparse
import json
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from app.errors import CommandError
from app.outputs import atomic_output, check_input, check_output, open_input, sidecar, write_text

ZIP_MAGIC = b"PK\x03\x04"  # torch.save's format: a model file, not a JSON config
# torch's legacy format (before 1.6) opens with a pickle of its magic number, 0x1950A86A20F9469CFC6C
LEGACY_TORCH_MAGIC = b"\x80\x02\x8a\nl\xfc\x9cF\xf9 j\xa8P\x19"


def register(commands: argparse._SubParsersAction) -> None:
    feats = commands.add_parser(
        "features", help="the EMPATHIC features of an OpenFace CSV, with a summary",
        description="Read an OpenFace 2.x FeatureExtraction CSV, compute the features the"
                    " reaction mapping sees (35 action-unit values and 54 head-motion values"
                    " per frame, max-pooled) and print a summary: frames, lost faces, nod and"
                    " shake energy, the most active action units. The file is streamed, so"
                    " its length does not matter.",
    )  # fmt: skip
    feats.add_argument("csv", type=Path, metavar="IN.csv")
    feats.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="OUT.csv",
        help="write the per-frame features to this CSV (its feature config beside it, as"
        " OUT.csv.config.json)",
    )
    feats.add_argument(
        "--config",
        type=Path,
        default=None,
        metavar="FILE",
        help="the feature config to use: a feature-config JSON (as written beside --out), a"
        " model file (.pt) or its summary JSON, or 'default' (the packaged model's);"
        " default: the thesis's",
    )
    feats.add_argument("--force", action="store_true", help="replace an existing OUT.csv")
    feats.set_defaults(run=_features)


def feature_config(path: Path | None):
    """The feature config named by ``--config`` (see its help)."""
    from reaction.features import FeatureConfig, FeatureConfigError
    from reaction.jsonfile import read_json

    if path is None:
        return FeatureConfig()
    is_model = os.fspath(path) == "default"  # the packaged model's name (reaction.mapping)
    if not is_model:
        with open_input(path, "feature config") as f:  # a FIFO would block this read
            head = f.read(len(LEGACY_TORCH_MAGIC))
            is_model = head.startswith(ZIP_MAGIC) or head == LEGACY_TORCH_MAGIC
    if is_model:  # torch is imported only then: it costs a second and a half
        from reaction.mapping import load_model

        return load_model(path).features
    data = read_json(path, "feature config")
    if isinstance(data, dict) and "feature_config" in data:  # a model's summary JSON
        data = data["feature_config"]
    try:
        return FeatureConfig.from_dict(data)
    except FeatureConfigError as e:
        raise CommandError(path, str(e)) from None


def _frames(path: Path) -> Iterator:
    """The frames of an OpenFace CSV, one line at a time (errors name the line)."""
    from reaction.openface import OpenFaceError, OpenFaceParser, decode_line

    source = str(path)
    parser = None
    header = None
    with open_input(path, "OpenFace CSV") as f:
        for lineno, raw in enumerate(f, start=1):
            text = decode_line(raw[:-1] if raw.endswith(b"\n") else raw, source, lineno)
            if parser is None:
                # Line 1 is the header, as for read_openface; a file of blank lines is empty.
                header = text if header is None else header
                if not text.strip():
                    continue
                parser = OpenFaceParser(header, source, 1)
                if lineno == 1:
                    continue
            row = parser.parse_line(text, lineno)
            if row is not None:
                yield parser.to_frame(row)
    if parser is None:
        raise OpenFaceError(source, 1, "empty file (not an OpenFace 2.x FeatureExtraction file?)")


@dataclass
class _Summary:
    """Running totals for the printed summary (nothing per frame is kept)."""

    n: int = 0
    first_t: float = 0.0
    last_t: float = 0.0
    face_lost: int = 0
    nan_frames: int = 0
    valid: int = 0
    nod: float = 0.0
    shake: float = 0.0
    au_r: np.ndarray = field(default_factory=lambda: np.zeros(17))

    def add(self, frame, head: np.ndarray) -> None:
        if self.n == 0:
            self.first_t = frame.timestamp
        self.n += 1
        self.last_t = frame.timestamp
        finite = bool(
            np.isfinite(frame.pose).all()
            and np.isfinite(frame.au_r).all()
            and np.isfinite(frame.au_c).all()
        )
        if not frame.success:
            self.face_lost += 1
        elif not finite:
            self.nan_frames += 1
        else:
            self.valid += 1
            self.nod += float(head[0])
            self.shake += float(head[1])
            self.au_r += frame.au_r


def _features(args: argparse.Namespace) -> int:
    from reaction.features import FAU_NAMES, StreamingExtractor, head_feature_names
    from reaction.schema import AU_R_COLUMNS

    # inputs first: a FIFO or a device is refused before anything is checked or written
    check_input(args.csv, "OpenFace CSV")
    if args.config is not None and os.fspath(args.config) != "default":
        check_input(args.config, "feature config")
    config_out = None
    if args.out is not None:
        inputs = [args.csv, args.config]
        check_output(args.out, inputs=inputs, force=args.force)
        config_out = sidecar(args.out, "config.json")
        check_output(config_out, inputs=inputs, force=args.force, what="feature config")
    config = feature_config(args.config)
    # Windows are never served here: the extractor keeps only what its arithmetic needs.
    extractor = StreamingExtractor(config, keep_frames=1)
    summary = _Summary()
    names = ["timestamp", "face", *FAU_NAMES, *head_feature_names(config)]
    row_format = ",".join(["%.6g"] * len(names)) + "\n"  # what numpy.savetxt wrote

    def run(sink) -> None:
        if sink is not None:
            sink.write(", ".join(names) + "\n")
        for frame in _frames(args.csv):
            fau, head, face = extractor.push(frame)
            summary.add(frame, head)
            if sink is not None:
                sink.write(row_format % (frame.timestamp, face, *fau, *head))

    if args.out is None:
        run(None)
    else:
        with atomic_output(args.out) as tmp, open(tmp, "w", encoding="utf-8") as sink:
            run(sink)
            sink.flush()
            os.fsync(sink.fileno())
        write_text(config_out, json.dumps(config.to_dict(), indent=2) + "\n")

    s = summary
    duration = s.last_t - s.first_t
    print(
        f"{args.csv}: {s.n} frames, {duration:.2f} s"
        + (f" ({(s.n - 1) / duration:.1f} fps)" if duration > 0 else "")
    )
    print(
        f"  face lost: {s.face_lost} frames ({s.face_lost / max(s.n, 1):.1%});"
        f" tracked frames with missing values: {s.nan_frames}"
    )
    if s.valid:
        nod, shake = s.nod / s.valid, s.shake / s.valid
        ratio = nod / shake if shake > 0 else float("inf")
        print(
            f"  head motion: nod energy {nod:.4f}, shake energy {shake:.4f} (nod/shake {ratio:.1f})"
        )
        au_r = s.au_r / s.valid
        order = np.argsort(-au_r)[:5]
        tops = ", ".join(f"{AU_R_COLUMNS[j][:-2]} {au_r[j]:.2f}" for j in order)
        print(f"  most active action units (mean intensity 0-5): {tops}")
    if args.out is not None:
        print(f"  features written to {args.out} (feature config in {config_out})")
    return 0
