"""``empathic face extract``: OpenFace-style facial features from a video file or a webcam,
with the face pipeline of :mod:`reaction.face` (no OpenFace needed; docs/face.md)."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from app.argtypes import POSITIVE_INT, int_in
from app.errors import CommandError
from app.outputs import check_output, check_output_dir, sidecar, write_bytes, write_text

# The backends reaction.face.pipeline knows (kept here so that --help needs no import of it).
BACKENDS = ("dlib", "mediapipe")
FORMAT = "empathic-face-extract/1"


def register(commands: argparse._SubParsersAction) -> None:
    face = commands.add_parser("face", help="facial features from a video or a webcam")
    fsub = face.add_subparsers(dest="face_command", metavar="COMMAND", required=True)
    ext = fsub.add_parser(
        "extract", help="a video file or a webcam -> an OpenFace 2.x CSV",
        description="Run the face pipeline (face landmarks, head pose by solvePnP on a generic"
                    " 3-D face, action units estimated from landmark geometry against a"
                    " per-person neutral baseline: docs/face.md) over every frame of VIDEO or"
                    " of webcam N, and write the frames as an OpenFace 2.x FeatureExtraction"
                    " CSV that `empathic features` and datasets (docs/dataset.md) read. Frames"
                    " without a face are kept with success 0. The pipeline's config and"
                    " description (backend, estimated and constant action units) go beside"
                    " the CSV as OUT.csv.face.json. Keep the first seconds neutral: the"
                    " baseline forms from them.",
        epilog="A video file is timestamped frame / fps, a webcam by its clock since opening."
               " Ctrl-C: on a video file it interrupts (exit 130, nothing written); on a webcam"
               " it is the way to stop recording - the frames so far are written and the"
               " command succeeds (so does --max-frames). The CSV is written only once"
               " complete: a failed run leaves none. Licence: dlib's 68-point model is for"
               " non-commercial use (docs/face.md).",
    )  # fmt: skip
    ext.add_argument("video", type=Path, nargs="?", metavar="VIDEO", help="a video file")
    ext.add_argument(
        "--camera",
        type=int_in(0, 10_000),  # OpenCV fails inside on indices past a C int
        default=None,
        metavar="N",
        help="read webcam N instead of VIDEO",
    )
    ext.add_argument(
        "--out", type=Path, required=True, metavar="OUT.csv", help="the OpenFace CSV to write"
    )
    ext.add_argument(
        "--backend",
        choices=BACKENDS,
        default="dlib",
        help="face landmarks: dlib's 68 points (default) or mediapipe's FaceMesh (optional"
        " install, docs/face.md)",
    )
    ext.add_argument(
        "--detect-every",
        type=POSITIVE_INT,
        default=None,
        metavar="N",
        help="run the face detector every N frames, tracking in between (default: the"
        " pipeline's, 10); it also runs whenever the face was lost",
    )
    ext.add_argument(
        "--preview",
        type=Path,
        default=None,
        metavar="DIR",
        help="save frames with the landmarks drawn as PNGs here (new or empty folder)",
    )
    ext.add_argument(
        "--preview-every",
        type=POSITIVE_INT,
        default=30,
        metavar="K",
        help="with --preview: every K-th frame (default 30)",
    )
    ext.add_argument(
        "--max-frames", type=POSITIVE_INT, default=None, metavar="N", help="stop after N frames"
    )
    ext.add_argument(
        "--force",
        action="store_true",
        help="replace an existing OUT.csv (and its sidecar); write into a non-empty --preview",
    )
    ext.set_defaults(run=_extract)


def _config(args: argparse.Namespace):
    from reaction.face import FaceConfig

    kwargs = {"backend": args.backend}
    if args.detect_every is not None:
        kwargs["detect_every"] = args.detect_every
    try:
        return FaceConfig(**kwargs)
    except ValueError as e:  # FaceConfig's own checks: name the option
        raise CommandError("--detect-every" if "detect_every" in str(e) else "--backend",
                           str(e)) from None  # fmt: skip


def _extract(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    if (args.video is None) == (args.camera is None):
        raise CommandError("VIDEO", "give a video file or --camera N (one of them)")
    if args.camera is not None and args.camera < 0:
        raise CommandError("--camera", f"{args.camera}: a device index is 0 or more")
    if args.preview is None and args.preview_every != 30:
        raise CommandError("--preview-every", "only with --preview DIR")
    inputs = [args.video]
    check_output(args.out, inputs=inputs, force=args.force)
    meta_path = sidecar(args.out, "face.json")
    check_output(meta_path, inputs=inputs, force=args.force, what="pipeline description")
    if args.preview is not None:
        check_output_dir(args.preview, inputs=[*inputs, args.out], force=args.force,
                         what="preview folder")  # fmt: skip
    config = _config(args)

    import cv2

    from reaction.face import FacePipeline, draw_landmarks, frames_to_stream, open_video
    from reaction.openface import write_openface

    source = args.video if args.video is not None else args.camera
    video = open_video(source)  # CaptureError: "camera N: ..." / "<path>: ..."
    results = []
    stopped = None
    started = time.monotonic()
    try:
        pipeline = FacePipeline(config, fps=video.fps, image_size=video.size)
        total = video.n_frames
        if args.max_frames is not None:
            total = args.max_frames if total is None else min(total, args.max_frames)
        bar = tqdm(total=total, desc="face", unit="frame", leave=False, file=sys.stderr)
        try:
            for index, stamp, image in video.frames():
                result = pipeline.process(image, stamp, index)
                results.append(result)
                if args.preview is not None and index % args.preview_every == 0:
                    ok, png = cv2.imencode(".png", draw_landmarks(image, result))
                    if not ok:
                        raise CommandError(args.preview, "could not encode a preview PNG")
                    write_bytes(args.preview / f"frame_{index:06d}.png", png.tobytes())
                bar.update(1)
                if args.max_frames is not None and len(results) >= args.max_frames:
                    stopped = f"--max-frames {args.max_frames}"
                    break
        except KeyboardInterrupt:
            if not video.is_camera:
                raise  # a file's run was interrupted: nothing is written (exit 130)
            stopped = "Ctrl-C"  # the way to end a webcam recording: keep what was read
        finally:
            bar.close()
        describe = pipeline.describe()
        close = getattr(pipeline, "close", None)
        if close is not None:
            close()
    finally:
        video.close()
    if not results:
        raise CommandError(video.name, "no frame was read; nothing written")
    elapsed = time.monotonic() - started
    stream = frames_to_stream(results, source=video.name)
    write_openface(stream, args.out)
    meta = {
        "format": FORMAT,
        "input": video.name if video.is_camera else os.fspath(args.video),
        "camera": video.is_camera,
        "fps": video.fps,
        "size": list(video.size),
        "frames": len(stream),
        "tracked": int(stream.success.sum()),
        "stopped_by": stopped,
        "config": config.to_dict(),
        "pipeline": describe,
    }
    write_text(meta_path, json.dumps(meta, indent=2, default=str) + "\n")
    n, tracked = len(stream), int(stream.success.sum())
    print(
        f"{video.name}: {n} frames, face tracked in {tracked} ({tracked / n:.1%}),"
        f" {n / elapsed:.1f} frames/s" + (f"; stopped by {stopped}" if stopped else "")
    )
    print(f"  written {args.out} (pipeline description in {meta_path})")
    if args.preview is not None:
        print(f"  previews in {args.preview}")
    return 0
