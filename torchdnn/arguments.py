"""Command-line arguments shared by the sub-commands (``run``, ``sweep``, ``train``, ...).

Kept free of torch so that parsing and ``--help`` stay fast, and below every command
module, so that none of them imports :mod:`torchdnn.cli` (the top of the layers).
"""

from __future__ import annotations

import argparse


def add_threads_argument(parser: argparse.ArgumentParser) -> None:
    """``--threads N``: torch's intra-op threads (the policy of :mod:`torchdnn.threads`)."""
    parser.add_argument("--threads", type=int, default=None, metavar="N",
                        help="intra-op threads of torch (default 1, or $TORCHDNN_THREADS; "
                        "0 = torch's default of one per core)")
