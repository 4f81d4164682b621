"""Load (or train) a model, export its vector field, and run it without torchdnn.

With a folder argument, the model that ``torchdnn fit`` wrote there is loaded
(``torchdnn.load_model``, float64); without one, a small DNN is fitted here to the
derivatives of a pendulum. ``torchdnn.export`` writes ``f(x, u) -> dx/dt`` as TorchScript;
a fresh Python process, where importing torchdnn is blocked, loads it with plain
``torch.jit.load`` and evaluates it. Prints the largest difference to the module.

Run: ``python examples/export_and_run.py [MODEL_DIR]``.
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
from pathlib import Path

import torch

import torchdnn

#: the deployment side: plain torch (torchdnn imports are made to fail to prove it)
PLAIN_TORCH = """
import sys
class NoTorchdnn:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] == "torchdnn":
            raise ImportError("no torchdnn here")
sys.meta_path.insert(0, NoTorchdnn())
import torch
f = torch.jit.load(sys.argv[1])
x, u = torch.load(sys.argv[2])
torch.save(f(x, u).detach(), sys.argv[3])
"""


def fitted_model() -> torchdnn.DNNIdentifier:
    """A DNN fitted (equation error, 150 Adam steps) to a damped pendulum's dx/dt."""
    f64 = torch.float64
    g = torch.Generator().manual_seed(0)
    x = 2 * torch.rand(256, 2, generator=g, dtype=f64) - 1
    u = torch.rand(256, 1, generator=g, dtype=f64) - 0.5
    dx = torch.stack([x[:, 1], -torch.sin(x[:, 0]) - 0.3 * x[:, 1] + u[:, 0]], -1)
    model = torchdnn.DNNIdentifier(2, 1, A=-1.0, input_matrix=[[0.0], [1.0]], dtype=f64)
    opt = torch.optim.Adam(model.parameters(), lr=0.05)
    for _ in range(150):
        opt.zero_grad()
        (model(x, u) - dx).pow(2).mean().backward()
        opt.step()
    return model


def main(model_dir: str | None = None) -> float:
    torchdnn.set_threads()
    model = torchdnn.load_model(model_dir) if model_dir else fitted_model()
    with tempfile.TemporaryDirectory() as tmp:
        art = torchdnn.export(model, Path(tmp) / "field.pt")  # format="torchscript"
        x = torch.randn(5, model.n, dtype=torch.float64)
        u = torch.randn(5, model.m, dtype=torch.float64)
        torch.save((x, u), Path(tmp) / "in.pt")
        script = Path(tmp) / "plain_torch.py"
        script.write_text(PLAIN_TORCH)
        subprocess.run([sys.executable, "-I", str(script), str(art), str(Path(tmp) / "in.pt"),
                        str(Path(tmp) / "out.pt")], check=True)
        got = torch.load(Path(tmp) / "out.pt")
    with torch.no_grad():
        diff = float((got - model(x, u)).abs().max())
    print(f"exported f(x, u) run by plain torch: max |difference| to the module {diff:.2e}")
    return diff


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else None)
