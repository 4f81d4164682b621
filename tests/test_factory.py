"""The factory's tables of identifiers and learning laws."""

from __future__ import annotations

import pytest

from torchdnn.factory import IDENTIFIERS, LAWS, build_identifier, build_law
from torchdnn.identifiers.dnn import DNNIdentifier
from torchdnn.laws.riccati import RiccatiLaw
from torchdnn.laws.sliding_mode import SlidingModeLaw


def test_factory_tables_hold_classes():
    assert IDENTIFIERS["dnn"] is DNNIdentifier
    assert LAWS["riccati"] is RiccatiLaw and LAWS["sliding_mode"] is SlidingModeLaw
    with pytest.raises(ValueError, match=r"law \(riccati\)"):
        build_law({"type": "riccati", "bogus": 1},
                  build_identifier({"type": "dnn", "n": 2, "input_mode": "none"}))
