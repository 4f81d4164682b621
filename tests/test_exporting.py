"""``torchdnn export`` / ``torchdnn.export``: a trained identifier's vector field that plain
torch loads and calls as f(x, u) -> dx/dt with torchdnn blocked from import."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest
import torch

from torchdnn.cli import main
from torchdnn.exporting import export
from torchdnn.identifiers import DNNIdentifier
from torchdnn.training.fit import load_model
from torchdnn.training.trainer import train_from_config

F64 = torch.float64

#: run in a fresh interpreter (-I: no PYTHONPATH, no user site) where importing torchdnn
#: raises: the artefact must need plain torch only
STANDALONE = textwrap.dedent("""
    import json, sys
    class Block:
        def find_spec(self, name, path=None, target=None):
            if name == "torchdnn" or name.startswith("torchdnn."):
                raise ImportError("torchdnn is blocked in this test")
            return None
    sys.meta_path.insert(0, Block())
    import torch
    fmt, art, inp, out = sys.argv[1:5]
    f = torch.jit.load(art) if fmt == "torchscript" else torch.export.load(art).module()
    x, u = torch.load(inp)
    torch.save(f(x, u), out)
    print(json.dumps({"torchdnn_loaded": any(m.startswith("torchdnn") for m in sys.modules)}))
""")


@pytest.fixture(scope="module")
def model_dir(ds, tmp_path_factory):
    out = tmp_path_factory.mktemp("fit")
    cfg = {"dataset": {"dir": "unused"}, "out": str(out),
           "model": {"kind": "dnn", "A": -2.0},
           "windows": {"length": 10, "stride": 5, "batch_size": 8},
           "train": {"lr": 0.05, "patience": 0, "figure_every": 0, "max_steps": 3,
                     "max_epochs": 100},
           "eval": {"baselines": []}}
    return train_from_config(cfg, progress=False, dataset=ds)["dir"]


def _run_standalone(tmp_path, fmt, artefact, x, u):
    inp, out = tmp_path / "in.pt", tmp_path / "out.pt"
    torch.save((x, u), inp)
    script = tmp_path / "standalone.py"
    script.write_text(STANDALONE)
    res = subprocess.run([sys.executable, "-I", str(script), fmt, str(artefact), str(inp),
                          str(out)], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    assert json.loads(res.stdout.strip().splitlines()[-1]) == {"torchdnn_loaded": False}
    return torch.load(out)


@pytest.mark.parametrize("fmt, suffix", [("torchscript", ".pt"), ("exported", ".pt2")])
def test_cli_export_runs_without_torchdnn_and_equals_the_module(model_dir, tmp_path, fmt,
                                                                suffix):
    art = tmp_path / f"field{suffix}"
    assert main(["export", str(model_dir), "--out", str(art), "--format", fmt]) == 0
    model = load_model(model_dir)
    g = torch.Generator().manual_seed(5)
    x = torch.randn(13, model.n, generator=g, dtype=F64)
    u = torch.randn(13, model.m, generator=g, dtype=F64)
    got = _run_standalone(tmp_path, fmt, art, x, u)
    with torch.no_grad():
        want = model(x, u)
    assert got.dtype == F64 and got.shape == (13, model.n)
    assert float((got - want).abs().max()) <= 1e-12 * max(1.0, float(want.abs().max()))
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_existing_out_is_refused_unless_force(model_dir, tmp_path, capsys):
    art = tmp_path / "f.pt"
    art.write_bytes(b"keep")
    assert main(["export", str(model_dir), "--out", str(art)]) == 2
    assert "exists; pass --force" in capsys.readouterr().err
    assert art.read_bytes() == b"keep"
    assert main(["export", str(model_dir), "--out", str(art), "--force"]) == 0
    assert torch.jit.load(str(art)) is not None


def test_export_of_a_module_and_bad_input(tmp_path):
    dnn = DNNIdentifier(2, 2, A=-1.5, W1=[[0.3, -1.0], [0.2, 0.4]], dtype=F64)
    before = {k: v.clone() for k, v in dnn.state_dict().items()}
    p = export(dnn, tmp_path / "m.pt")
    f = torch.jit.load(str(p))
    x, u = torch.randn(4, 2, dtype=F64), torch.randn(4, 2, dtype=F64)
    assert torch.equal(f(x, u), dnn(x, u))
    assert all(torch.equal(before[k], v) for k, v in dnn.state_dict().items())
    files = {"torchdnn.json": ""}
    torch.jit.load(str(p), _extra_files=files)
    assert json.loads(files["torchdnn.json"])["n"] == 2
    with pytest.raises(ValueError, match="format: expected one of"):
        export(dnn, tmp_path / "x.pt", "pickle")
    with pytest.raises(ValueError, match="no trained model"):
        export(tmp_path, tmp_path / "y.pt")
    with pytest.raises(ValueError, match="expected an identifier with sizes"):
        export(torch.nn.Linear(2, 2), tmp_path / "z.pt")


def test_onnx_export_matches_where_installed(tmp_path):
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    import onnxruntime

    dnn = DNNIdentifier(2, 2, A=-1.5, W1=[[0.3, -1.0], [0.2, 0.4]], dtype=F64)
    p = export(dnn, tmp_path / "m.onnx", "onnx")
    sess = onnxruntime.InferenceSession(str(p))
    x, u = torch.randn(5, 2, dtype=F64), torch.randn(5, 2, dtype=F64)
    got = torch.as_tensor(sess.run(["dxdt"], {"x": x.numpy(), "u": u.numpy()})[0])
    assert float((got - dnn(x, u)).abs().max()) <= 1e-12
