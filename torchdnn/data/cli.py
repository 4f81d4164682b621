"""``torchdnn generate RECIPE [--out DIR] [--force]``: simulate a recipe, write the dataset.

Exit status: 0 written; 1 the simulation diverged or a file could not be written;
2 a bad recipe or an output folder that is refused; 130 interrupted (Ctrl-C). In every
case but 0 nothing that loads as a dataset was written.
"""

from __future__ import annotations

import argparse
import sys


def _cmd_generate(args: argparse.Namespace) -> int:
    from torchdnn.data.generate import GenerationFailed, generate_dataset, load_dataset
    from torchdnn.data.recipe import RecipeError
    from torchdnn.io import OutputDirError, OutputExistsError

    def error(msg: str, code: int) -> int:
        print(f"torchdnn generate: error: {msg}", file=sys.stderr)
        return code

    try:
        out = generate_dataset(args.recipe, args.out, progress=not args.quiet,
                               force=args.force)
        ds = load_dataset(out)
    except KeyboardInterrupt:
        print("torchdnn generate: interrupted; nothing was written", file=sys.stderr)
        return 130
    except GenerationFailed as exc:
        return error(str(exc), 1)
    except (RecipeError, OutputExistsError, OutputDirError, NotADirectoryError,
            ValueError) as exc:
        return error(str(exc), 2)
    except OSError as exc:
        return error(f"{exc}; nothing was written", 1)
    print(f"wrote {out}: " + ", ".join(f"{k} {v} trajectories"
                                       for k, v in ds.manifest["splits"].items())
          + f", {ds.manifest['n_samples']} samples each")
    return 0


def register(subparsers) -> None:
    g = subparsers.add_parser(
        "generate", help="simulate a dataset recipe (YAML) into npz files",
        description="Simulate a dataset recipe (see datasets/README.md) and write train/val/"
                    "test .npz files and manifest.json. Nothing is written unless the whole "
                    "dataset was simulated.")
    g.add_argument("recipe", help="recipe YAML, e.g. datasets/van_der_pol.yaml")
    g.add_argument("--out", default=None, help="output folder (default datasets/generated/NAME)")
    g.add_argument("--force", action="store_true",
                   help="write into a non-empty output folder (replacing the dataset there)")
    g.add_argument("--quiet", action="store_true", help="no progress bar")
    g.set_defaults(func=_cmd_generate)
