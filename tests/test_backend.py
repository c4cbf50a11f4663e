"""The backend layer: each installed backend's primitives against numpy."""

from __future__ import annotations

import numpy as np
import pytest

from lvlgpu.backend import available_backends, get_backend
from lvlgpu.errors import BackendUnavailable

from conftest import has_cuda

BACKENDS = available_backends()


@pytest.mark.parametrize("name", BACKENDS)
def test_scatter_add_matches_bincount(name):
    be = get_backend(name)
    rng = np.random.default_rng(0)
    idx = rng.integers(0, 50, 10_000)
    vals = rng.normal(size=(10_000, 3)).astype(np.float32)
    ref = np.stack([np.bincount(idx, weights=vals[:, c], minlength=50) for c in range(3)], 1)
    got = be.to_numpy(be.scatter_add(be.asarray(idx), be.asarray(vals), 50))
    np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-3)
    got1 = be.to_numpy(be.scatter_add(be.asarray(idx), be.asarray(vals[:, 0]), 50))
    np.testing.assert_allclose(got1, ref[:, 0], rtol=1e-4, atol=1e-3)
    counts = be.to_numpy(be.bincount(be.asarray(idx), 50))
    np.testing.assert_array_equal(counts, np.bincount(idx, minlength=50))


@pytest.mark.parametrize("name", BACKENDS)
def test_transfer_round_trip_and_jit(name):
    be = get_backend(name)
    a = np.arange(12, dtype=np.float32).reshape(3, 4)
    x = be.asarray(a)
    f = be.jit(lambda t: be.xp.sum(t * 2, axis=1))
    np.testing.assert_allclose(be.to_numpy(be.block(f(x))), (a * 2).sum(1))
    assert be.to_numpy(be.asarray(a, dtype=np.float32)).dtype == np.float32


def test_unknown_backend_and_device():
    with pytest.raises(BackendUnavailable, match="--backend"):
        get_backend("cupy")
    with pytest.raises(BackendUnavailable, match="--device"):
        get_backend("numpy", "cuda")


@pytest.mark.skipif("torch" not in BACKENDS or has_cuda(), reason="needs torch without CUDA")
def test_torch_cuda_absent_is_clear():
    with pytest.raises(BackendUnavailable, match="no CUDA device"):
        get_backend("torch", "cuda")


def test_missing_backend_names_the_extra(monkeypatch):
    import builtins

    real_import = builtins.__import__

    def fake_import(name, *args, **kwargs):
        if name == "jax" or name.startswith("jax."):
            raise ImportError("no jax")
        return real_import(name, *args, **kwargs)

    get_backend.cache_clear()
    monkeypatch.setattr(builtins, "__import__", fake_import)
    try:
        with pytest.raises(BackendUnavailable, match=r"lvlgpu\[jax\]"):
            get_backend("jax")
    finally:
        monkeypatch.undo()
        get_backend.cache_clear()


@pytest.mark.gpu
@pytest.mark.skipif(not has_cuda(), reason="no CUDA device")
def test_torch_cuda_scatter_add():
    be = get_backend("torch", "cuda")
    idx = np.array([0, 1, 1, 3])
    vals = np.ones(4, np.float32)
    np.testing.assert_array_equal(be.to_numpy(be.scatter_add(be.asarray(idx), be.asarray(vals), 4)),
                                  [1, 2, 0, 1])
