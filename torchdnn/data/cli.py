"""``torchdnn generate RECIPE [--out DIR]``: simulate a recipe and write the dataset."""

from __future__ import annotations

import argparse
import sys


def _cmd_generate(args: argparse.Namespace) -> int:
    from torchdnn.data.generate import generate_dataset, load_dataset
    from torchdnn.data.recipe import RecipeError

    try:
        out = generate_dataset(args.recipe, args.out, progress=not args.quiet)
        ds = load_dataset(out)
    except (RecipeError, ValueError) as exc:
        print(f"torchdnn generate: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {out}: " + ", ".join(f"{k} {v} trajectories"
                                       for k, v in ds.manifest["splits"].items())
          + f", {ds.manifest['n_samples']} samples each")
    return 0


def register(subparsers) -> None:
    g = subparsers.add_parser("generate", help="simulate a dataset recipe (YAML) into npz files")
    g.add_argument("recipe", help="recipe YAML, e.g. datasets/van_der_pol.yaml")
    g.add_argument("--out", default=None, help="output folder (default datasets/generated/NAME)")
    g.add_argument("--quiet", action="store_true", help="no progress bar")
    g.set_defaults(func=_cmd_generate)
