"""Identifiers: DNNs (single- and multilayer), RHONN and RBF networks as ``nn.Module`` s."""

from torchdnn.identifiers.activations import (
    ShiftedLogistic,
    Sigmoid,
    TanhPower,
    make_activation,
)
from torchdnn.identifiers.dnn import DNNIdentifier
from torchdnn.identifiers.multilayer import MultilayerDNN
from torchdnn.identifiers.rbf import RBFNetwork, grid_centres
from torchdnn.identifiers.rhonn import RHONN, HighOrderTerms, first_order_terms, ricalde_terms

__all__ = ["DNNIdentifier", "MultilayerDNN", "RHONN", "HighOrderTerms", "RBFNetwork",
           "Sigmoid", "ShiftedLogistic", "TanhPower", "make_activation",
           "grid_centres", "first_order_terms", "ricalde_terms"]
