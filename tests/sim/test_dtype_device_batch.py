"""dtype and device follow the user; simulate never converts a module unasked; the batch
is inferred from the overrides."""

from __future__ import annotations

import pytest
import torch

from torchdnn.identifiers import RHONN, DNNIdentifier, MultilayerDNN, RBFNetwork
from torchdnn.laws import RiccatiLaw
from torchdnn.laws.base import identifier_wiring
from torchdnn.plants import Lorenz
from torchdnn.sim import ClosedLoop, simulate


@pytest.mark.usefixtures("default_float32")
@pytest.mark.parametrize("make", [
    lambda **kw: DNNIdentifier(2, 2, **kw), lambda **kw: MultilayerDNN(2, 2, k=4, **kw),
    lambda **kw: RHONN(2, **kw), lambda **kw: RBFNetwork([[0.0], [1.0]], **kw)])
def test_modules_default_to_torch_default_dtype_and_take_dtype(make):
    m = make()
    assert {p.dtype for p in (*m.parameters(), *m.buffers()) if p.is_floating_point()} == \
        {torch.float32}
    m64 = make(dtype=torch.float64)
    assert {p.dtype for p in (*m64.parameters(), *m64.buffers())
            if p.is_floating_point()} == {torch.float64}
    assert m64.to(torch.float32).state_dict().keys() == m.state_dict().keys()


def test_forward_follows_to():
    m = DNNIdentifier(2, 2, A=-0.3, W1=[[0.1, 0.2], [0.3, 0.4]], dtype=torch.float32)
    x = torch.tensor([[0.5, -0.5]], dtype=torch.float32)
    y32 = m(x, x)
    assert y32.dtype == torch.float32
    m.to(torch.float64)
    y64 = m(x.double(), x.double())
    assert y64.dtype == torch.float64
    # float32 stores the parameters to ~6e-8 relative
    assert torch.allclose(y64, y32.double(), rtol=0, atol=1e-6)


def _lorenz_loop(dnn):
    law = RiccatiLaw(dnn)
    return ClosedLoop({"plant": Lorenz(), "dnn": dnn, "law": law}, identifier_wiring())


def test_simulate_refuses_a_mixed_loop_naming_the_module_and_never_converts():
    dnn = DNNIdentifier(3, 3, A=-8.0, dtype=torch.float32)
    loop = _lorenz_loop(dnn)
    with pytest.raises(ValueError, match=r"'dnn' \(DNNIdentifier\) holds torch.float32.*"
                                         r"convert=True"):
        simulate(loop, (0.0, 0.1), 0.01)
    assert dnn.W1.dtype == torch.float32 and dnn.A.dtype == torch.float32


def test_simulate_refuses_another_dtype_unless_convert():
    dnn = DNNIdentifier(3, 3, A=-8.0, dtype=torch.float64)
    loop = _lorenz_loop(dnn)
    with pytest.raises(ValueError, match=r"torch.float32 on cpu.*'dnn' \(DNNIdentifier\) "
                                         r"holds torch.float64"):
        simulate(loop, (0.0, 0.1), 0.01, dtype=torch.float32)
    assert dnn.W1.dtype == torch.float64  # untouched
    tr = simulate(loop, (0.0, 0.1), 0.01)  # the loop's own dtype
    assert tr["dnn.x_hat"].dtype == torch.float64
    tr = simulate(loop, (0.0, 0.1), 0.01, dtype=torch.float32, convert=True)
    assert tr["dnn.x_hat"].dtype == torch.float32 and dnn.W1.dtype == torch.float32
    tr = simulate(loop, (0.0, 0.1), 0.01)  # now the loop is float32
    assert tr["law.W1"].dtype == torch.float32


def test_tensorless_loop_runs_in_float64():
    tr = simulate(ClosedLoop({"plant": Lorenz()}), (0.0, 0.1), 0.01)
    assert tr["plant.x"].dtype == torch.float64


def test_batch_is_inferred_from_the_overrides():
    loop = ClosedLoop({"plant": Lorenz()})
    x = torch.tensor([[1.0, 2.0, 3.0], [-1.0, 0.5, 2.0]])
    tr = simulate(loop, (0.0, 0.1), 0.01, overrides={"plant.x": x})
    assert tr["plant.x"].shape[1] == 2
    assert torch.equal(tr["plant.x"][0], x)
    # a per-sample value is shared by the inferred batch
    loop2 = _lorenz_loop(DNNIdentifier(3, 3, A=-8.0, dtype=torch.float64))
    tr = simulate(loop2, (0.0, 0.1), 0.01,
                  overrides={"plant.x": x, "dnn.x_hat": torch.zeros(3)})
    assert tr["dnn.x_hat"].shape[1] == 2


def test_disagreeing_batches_are_named():
    loop = _lorenz_loop(DNNIdentifier(3, 3, A=-8.0, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"overrides\['plant.x'\] holds 2 samples, "
                                         r"overrides\['dnn.x_hat'\] holds 3 samples"):
        simulate(loop, (0.0, 0.1), 0.01,
                 overrides={"plant.x": torch.ones(2, 3), "dnn.x_hat": torch.ones(3, 3)})
    with pytest.raises(ValueError, match=r"batch=4, overrides\['plant.x'\] holds 2"):
        simulate(loop, (0.0, 0.1), 0.01, batch=4, overrides={"plant.x": torch.ones(2, 3)})
