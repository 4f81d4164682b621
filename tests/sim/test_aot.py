"""The on-disk cache of ahead-of-time compiled functions (torchdnn.sim.aot): the key
follows everything that changes the code, a stale or corrupt package is rebuilt, and a
valid one is loaded instead of compiled."""

from __future__ import annotations

import pytest
import torch

from torchdnn.sim import aot


class Affine(torch.nn.Module):
    def __init__(self, scale: float, bias: float):
        super().__init__()
        self.scale = scale
        self.register_buffer("bias", torch.full((3,), bias, dtype=torch.float64))

    def forward(self, x):
        return torch.sin(x) * self.scale + self.bias.to(x.dtype) @ torch.ones(3, 3, dtype=x.dtype)


def _args(rows: int = 2):
    return (torch.linspace(0, 1, 3 * rows, dtype=torch.float64).reshape(rows, 3),)


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv(aot.CACHE_ENV, str(tmp_path))
    return tmp_path / "aot"


def test_cache_dir_follows_the_environment(cache, monkeypatch, tmp_path):
    assert aot.cache_dir() == cache
    monkeypatch.delenv(aot.CACHE_ENV)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert aot.cache_dir() == tmp_path / "xdg" / "torchdnn" / "aot"


def test_key_changes_with_the_code_and_nothing_else():
    base = aot.function_key(Affine(2.0, 0.5), _args())
    assert aot.function_key(Affine(2.0, 0.5), _args()) == base  # the same loop: a hit
    assert aot.function_key(Affine(2.5, 0.5), _args()) != base  # a scalar of the code
    assert aot.function_key(Affine(2.0, 0.25), _args()) != base  # a buffer's values
    assert aot.function_key(Affine(2.0, 0.5), _args(3)) != base  # a shape
    assert aot.function_key(Affine(2.0, 0.5), (_args()[0].float(),)) != base  # a dtype
    assert aot.function_key(Affine(2.0, 0.5), _args(), tag="dt=0.002") != base


def test_small_matmul_mode_gives_the_same_products():
    a = torch.randn(4, 5, 6, dtype=torch.float64)
    b, v = torch.randn(6, 7, dtype=torch.float64), torch.randn(6, dtype=torch.float64)
    with aot.SmallMatmulAsSum():
        got, got_v = a @ b, torch.matmul(a, v)
    torch.testing.assert_close(got, a @ b, rtol=1e-13, atol=1e-13)
    torch.testing.assert_close(got_v, a @ v, rtol=1e-13, atol=1e-13)


def test_a_package_without_a_matching_checksum_is_not_loaded(cache):
    cache.mkdir(parents=True)
    bad = cache / "f-0.pt2"
    bad.write_bytes(b"not a package")
    assert aot._load(bad, _args(), None) is None  # no checksum file
    bad.with_suffix(".sha256").write_text("0" * 64)
    assert aot._load(bad, _args(), None) is None  # a checksum that does not match
    assert aot.clear_cache() == 2 and not any(cache.iterdir())


@pytest.mark.slow
def test_compile_hit_and_corrupt_package_rebuilt(cache):
    """One compilation (~1 min on 2 cores), a hit in a second call, and a corrupted
    package detected by its checksum and rebuilt."""
    m, args = Affine(2.0, 0.5), _args()
    want = m(*args)
    t1: dict = {}
    f = aot.aot_compiled(m, args, name="affine", timings=t1)
    assert t1["aot_hit"] == 0.0 and "aot_compile_s" in t1
    torch.testing.assert_close(f(*args)[0], want, rtol=1e-12, atol=1e-12)
    (pkg,) = cache.glob("affine-*.pt2")
    t2: dict = {}
    aot.aot_compiled(m, args, name="affine", timings=t2)
    assert t2["aot_hit"] == 1.0 and "aot_compile_s" not in t2
    data = bytearray(pkg.read_bytes())
    data[len(data) // 2] ^= 0xFF
    pkg.write_bytes(bytes(data))
    t3: dict = {}
    g = aot.aot_compiled(m, args, name="affine", timings=t3)
    assert t3["aot_hit"] == 0.0 and "aot_compile_s" in t3
    torch.testing.assert_close(g(*args)[0], want, rtol=1e-12, atol=1e-12)
