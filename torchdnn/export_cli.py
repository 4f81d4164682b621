"""``torchdnn export MODEL_DIR --out FILE [--format torchscript|exported|onnx]``: a trained
identifier's vector field ``f(x, u) -> dx/dt`` as a file plain torch loads
(:func:`torchdnn.exporting.export`).

Exit codes: 0 written, 2 bad input (a one-line error naming the argument or file).
"""

from __future__ import annotations

import argparse
import sys

FORMATS = ("torchscript", "exported", "onnx")


def register(subparsers) -> None:
    e = subparsers.add_parser(
        "export", help="write a trained model's vector field f(x, u) for plain torch",
        description="Write the vector field f(x, u) -> dx/dt of the model that `torchdnn "
        "fit` (or `torchdnn train`) wrote in MODEL_DIR as a standalone file: "
        "torchscript (torch.jit.load(FILE)(x, u)), exported (torch.export.load(FILE)"
        ".module()(x, u); name it .pt2) or onnx (needs the onnx extra). x (B, n), u (B, m), "
        "float64.")
    e.add_argument("model_dir", metavar="MODEL_DIR",
                   help="a `torchdnn fit` output folder or a model folder")
    e.add_argument("--out", required=True, metavar="FILE", help="the file to write "
                   "(refused if it exists, unless --force)")
    e.add_argument("--format", default="torchscript", choices=FORMATS)
    e.add_argument("--model", default="dnn", help="which model of a fit folder "
                   "(OUT/<model>; default dnn)")
    e.add_argument("--force", action="store_true", help="replace an existing --out")
    e.set_defaults(func=_cmd_export)


def _cmd_export(args: argparse.Namespace) -> int:
    from torchdnn.exporting import export

    try:
        path = export(args.model_dir, args.out, args.format, force=args.force,
                      model=args.model)
    except (ValueError, OSError) as exc:
        print(f"torchdnn export: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {path} ({args.format}): f(x, u) -> dx/dt")
    return 0
