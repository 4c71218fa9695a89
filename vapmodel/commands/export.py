"""`vapmodel export --checkpoint RUN --format onnx|hf --out DIR`.

``--format onnx``: the run's per-frame frontend as ONNX graphs and an ``engine.json``
(fp32, or int8 statically quantized on the real face crops of ``--calibrate SHARDS``),
measured against the torch model at export time; ``vapmodel predict/serve --engine DIR``
and ``StreamingPredictor.from_run(RUN, engine=DIR)`` run it. ``--format hf``: a model
folder (safetensors weights, config, model card) that ``--checkpoint`` accepts like a run.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from vapdata.cliutil import check_outputs, existing_dir, positive_float, positive_int


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", type=existing_dir, required=True, metavar="RUN", help="run directory of `vapmodel train`")
    parser.add_argument("--weights", choices=("best", "last"), default="best")
    parser.add_argument("--format", choices=("onnx", "hf"), required=True,
                        help="onnx: an inference engine folder; hf: a model folder (safetensors + model card)")
    parser.add_argument("--out", type=Path, required=True, help="the folder to write (new, or an earlier export of the same kind)")
    onnx = parser.add_argument_group("--format onnx")
    onnx.add_argument("--precision", choices=("fp32", "int8"), default="fp32",
                      help="int8: static quantization calibrated on --calibrate (parts that lose accuracy stay fp32)")
    onnx.add_argument("--calibrate", type=existing_dir, default=None, metavar="SHARDS",
                      help="built shards: their real face crops calibrate int8 and their last session measures the engine")
    onnx.add_argument("--sessions", type=positive_int, default=4, help="sessions of --calibrate read (the last is held out)")
    onnx.add_argument("--calibration-frames", type=positive_int, default=400, help="frames that calibrate int8")
    onnx.add_argument("--check-frames", type=positive_int, default=750, help="held-out frames streamed to measure the engine")
    onnx.add_argument("--max-int8-slowdown-ms", type=positive_float, default=None, metavar="MS",
                      help="a part stays fp32 when its int8 form is slower than fp32 by more than this, per run on "
                           "one thread (default 1.0: tiny graphs' per-call overhead passes, a slow int8 kernel does not)")
    parser.add_argument("--no-progress", action="store_true")


def add_engine_arguments(parser: argparse.ArgumentParser) -> None:
    """``--engine`` and ``--providers`` (vapmodel predict and serve)."""
    parser.add_argument("--engine", type=existing_dir, default=None, metavar="DIR",
                        help="engine folder of this run (`vapmodel export --format onnx`): its frontend runs in ONNX Runtime")
    parser.add_argument("--providers", type=provider_list, default=None, metavar="P[,P]",
                        help="ONNX Runtime execution providers for --engine, in order (default CPUExecutionProvider; "
                             "e.g. CUDAExecutionProvider,CPUExecutionProvider)")  # fmt: skip


def provider_list(text: str) -> list[str]:
    """``A,B`` → ["A", "B"] (checked against what is installed when the engine is opened)."""
    providers = [name.strip() for name in text.split(",") if name.strip()]
    if not providers:
        raise argparse.ArgumentTypeError("give one or more provider names, e.g. CPUExecutionProvider")
    return providers


def run(args: argparse.Namespace) -> int:
    check_outputs(dirs={"--out": args.out}, inputs=[args.checkpoint])
    if args.format == "hf":
        return _model_folder(args)
    from vapmodel.engine_export import export_engine

    info = export_engine(args.checkpoint, args.out, args.precision, args.calibrate, args.weights, args.sessions,
                         args.calibration_frames, args.check_frames, progress=not args.no_progress,
                         max_slowdown_ms=args.max_int8_slowdown_ms)  # fmt: skip
    parts = ", ".join(f"{part.name} {part.precision}" for part in info.parts)
    accuracy = info.accuracy
    print(f"engine {args.out} ({parts}): against torch over {accuracy.frames} held-out frames "
          f"max |dp| {accuracy.max_abs_diff:.2e}, mean {accuracy.mean_abs_diff:.2e}")  # fmt: skip
    return 0


# --- --format hf (helper "interop"'s model folder) ------------------------------------------


def _model_folder(args: argparse.Namespace) -> int:
    from vapmodel.model_folder import write_model_folder

    folder = write_model_folder(args.checkpoint, args.out, weights=args.weights)
    print(f"model folder: {folder}")
    return 0
