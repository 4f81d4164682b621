"""The learning gain of ``torchdnn fit --online riccati`` chosen from the data, so that
on-line learning never leaves the identifier worse than it starts.

The Riccati law (book ch. 2) moves ``W1`` at a rate proportional to ``K1`` times the
error and the features; a fixed ``K1 = 20`` suits the book's examples but on a user's
records it can make the identification error grow (measured on a two-tank CSV: RMS
0.18 -> 0.78 over 20 s). Rule (ours): replay the law on the *training* runs for each
``K1`` in :data:`CANDIDATES` (largest first) and for a reference gain of ``1e-12`` (no
learning: the initial model ``W1 = 0`` run alone); keep the largest ``K1`` whose RMS
of ``x_hat - x`` over the whole replay and over its last tenth are both no larger than
the reference's, and whose last tenth is no larger than its first (the error does not
grow while it learns). When none qualifies learning is switched off (the reference gain),
and the report says so. The chosen gain then runs on the test runs, with the
reference's RMS on the test runs reported beside it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

CANDIDATES = (20.0, 2.0, 0.2, 0.02)
NO_LEARNING = 1e-12


def online_riccati(ds, out: Path, cfg: dict[str, Any]) -> dict[str, Any]:
    """``--online riccati`` with the gain chosen from the training runs (module
    docstring); writes ``OUT/online.json`` / ``online.png`` of the test replay."""
    from torchdnn.io import atomic_write_json
    from torchdnn.training.fit import online_identification

    def replay(k1: float, split: str, write: bool = False) -> dict[str, Any]:
        return online_identification(ds, "riccati", out, cfg, split=split,
                                     gains={"K1": k1}, write=write)

    ref = replay(NO_LEARNING, "train")
    tried = []
    chosen = NO_LEARNING
    for k1 in CANDIDATES:
        r = replay(k1, "train")
        first = r["rms_over_time"][0]["rms"]
        ok = (r["status"] == "ok" and r["rms_all"] <= ref["rms_all"]
              and r["rms_last_bin"] <= ref["rms_last_bin"] and r["rms_last_bin"] <= first)
        tried.append({"K1": k1, "rms_all": r["rms_all"], "rms_last_bin": r["rms_last_bin"],
                      "status": r["status"], "not_worse": bool(ok)})
        if ok:
            chosen = k1
            break
    base = replay(NO_LEARNING, "test")
    res = replay(chosen, "test", write=True)
    res["gain_selection"] = {
        "rule": "largest K1 whose replay on the training runs is no worse (whole RMS and "
                "last tenth) than the initial model without learning and whose error does "
                "not grow (last tenth <= first tenth); none: learning off",
        "reference_train": {"rms_all": ref["rms_all"], "rms_last_bin": ref["rms_last_bin"]},
        "tried": tried, "chosen_K1": chosen, "learning": chosen != NO_LEARNING,
        "reference_test": {"rms_all": base["rms_all"], "rms_last_bin": base["rms_last_bin"]}}
    atomic_write_json(out / "online.json", res)
    return res
