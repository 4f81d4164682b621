"""Evaluate a trained identifier against the baselines on the test split:
``python training/evaluate.py CONFIG|MODEL_DIR|CKPT`` (same as ``torchdnn eval``)."""

import sys

from torchdnn.cli import main

if __name__ == "__main__":
    sys.exit(main(["eval", *sys.argv[1:]]))
