"""Train an identifier from a YAML config: ``python training/train.py training/configs/X.yaml``
(same as ``torchdnn train``)."""

import sys

from torchdnn.cli import main

if __name__ == "__main__":
    sys.exit(main(["train", *sys.argv[1:]]))
