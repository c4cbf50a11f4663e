"""Array backends: numpy (the reference, CPU default), torch and jax.

Kernels are written once against an array namespace ``xp`` (numpy itself, array-api-compat's
torch wrapper, or ``jax.numpy``) and call the few operations the array API leaves out through
the :class:`Backend` object: scatter-add, jit, host transfer, device synchronisation.

Float policy: float32 by default on every backend (points, images, NCC); float64 only where a
kernel says so (accumulating sums of many points, and the numpy reference where accuracy is
checked against ground truth).

torch and jax are imported only when selected, so ``lvlgpu --help`` and numpy runs never pay
for them.
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from lvlgpu.errors import BackendUnavailable

BACKEND_NAMES = ("numpy", "torch", "jax")


@dataclass(frozen=True, eq=False)
class Backend:
    """One array library on one device.

    Attributes:
        name: "numpy", "torch" or "jax".
        device: "cpu", "cuda" or "cuda:N".
        xp: the array namespace kernels use.
    """

    name: str
    device: str
    xp: Any = field(repr=False)
    _native: Any = field(repr=False, default=None)  # torch.device or jax Device

    # -- transfer ------------------------------------------------------------------------------
    def asarray(self, x, dtype=None):
        """Put ``x`` (numpy array, scalar or native array) on this backend's device."""
        if self.name == "numpy":
            return np.asarray(x, dtype=dtype)
        if self.name == "torch":
            import torch

            dt = None if dtype is None else _torch_dtype(dtype)
            if isinstance(x, torch.Tensor):
                return x.to(device=self._native, dtype=dt or x.dtype)
            arr = np.asarray(x)
            if arr.dtype == np.float64 and dtype is None:
                dt = torch.float64
            return torch.as_tensor(np.ascontiguousarray(arr), device=self._native, dtype=dt)
        import jax

        arr = x if _is_jax(x) else np.asarray(x)
        if dtype is not None:
            arr = arr.astype(dtype)
        return jax.device_put(arr, self._native)

    def to_numpy(self, x) -> np.ndarray:
        """Copy an array of this backend to host memory as numpy (a :class:`Padded` array's
        first ``n`` rows)."""
        if isinstance(x, np.ndarray):
            return x
        if isinstance(x, Padded):
            return self.to_numpy(x.data)[:x.n]
        if self.name == "torch":
            return x.detach().cpu().numpy()
        return np.asarray(x)

    def synchronize(self) -> None:
        """Wait for queued device work (benchmarks call this inside the timed region)."""
        if self.name == "torch" and self.device.startswith("cuda"):
            import torch

            torch.cuda.synchronize(self._native)

    def block(self, x):
        """Wait until ``x`` is computed (jax is asynchronous) and return it."""
        if self.name == "jax":
            # a host array (a kernel that padded and gathered on the host) is ready already
            wait = getattr(x, "block_until_ready", None)
            return x if wait is None else wait()
        self.synchronize()
        return x

    # -- the non-standard primitives ------------------------------------------------------------
    def scatter_add(self, index, values, size: int):
        """Sum ``values`` into ``size`` bins by integer ``index``.

        Args:
            index: (N,) integer bin of each value, 0 <= index < size.
            values: (N,) or (N, C) values.
            size: number of bins.

        Returns:
            (size,) or (size, C) sums, in the dtype of ``values``.
        """
        xp = self.xp
        if self.name == "numpy":
            values = np.asarray(values)
            if values.ndim == 1:
                return np.bincount(index, weights=values, minlength=size).astype(values.dtype, copy=False)
            out = np.empty((size, values.shape[1]), dtype=values.dtype)
            for c in range(values.shape[1]):
                out[:, c] = np.bincount(index, weights=values[:, c], minlength=size)
            return out
        if self.name == "torch":
            import torch

            out = torch.zeros((size,) + tuple(values.shape[1:]), dtype=values.dtype, device=values.device)
            return out.index_add_(0, index.to(torch.int64), values)
        out = xp.zeros((size,) + tuple(values.shape[1:]), dtype=values.dtype)
        return out.at[index].add(values)

    def bincount(self, index, size: int):
        """Count of each integer in ``index`` over ``size`` bins, as int64 (int32 on jax)."""
        if self.name == "numpy":
            return np.bincount(index, minlength=size)
        if self.name == "torch":
            import torch

            return torch.bincount(index.to(torch.int64), minlength=size)[:size]
        import jax.numpy as jnp

        return jnp.bincount(index, length=size)

    def jit(self, fn: Callable, **kwargs) -> Callable:
        """Compile ``fn`` where the backend can (jax.jit); elsewhere return it unchanged."""
        if self.name == "jax":
            import jax

            return jax.jit(fn, **kwargs)
        return fn


@dataclass(frozen=True, eq=False)
class Padded:
    """A backend array padded along its first axis to a :func:`size_bucket` (jax compiles one
    program per array shape, so kernels see a few bucketed shapes instead of every slab's own).

    Attributes:
        data: the padded array; rows ``n`` and after are padding (the producer says what they hold).
        n: the number of real rows.
    """

    data: Any
    n: int

    def __len__(self) -> int:
        return self.n


def size_bucket(n: int, minimum: int = 1024, per_octave: int = 4) -> int:
    """The padded length for ``n`` rows: ``minimum``, or the next of ``per_octave`` sizes evenly
    spaced in each octave (2**e, 1.25 * 2**e, 1.5 * 2**e, 1.75 * 2**e at 4). At most 25 %
    padding, and 4 compiled programs per doubling of the size."""
    n = int(n)
    if n <= minimum:
        return int(minimum)
    octave = (n - 1).bit_length() - 1  # 2**octave <= n - 1 < 2**(octave + 1)
    step = max(1, (1 << octave) // per_octave)
    return -(-n // step) * step


def finite_rows(points: np.ndarray) -> np.ndarray:
    """(N,) bool: the rows of a host (N, 3) array whose three values are all finite.

    Three column ANDs: ``np.isfinite(p).all(axis=1)`` reduces along the short axis, 20 times
    slower (65 ms against 3 ms on a million points).
    """
    fin = np.isfinite(points)
    return fin[:, 0] & fin[:, 1] & fin[:, 2]


def _is_jax(x) -> bool:
    return type(x).__module__.startswith("jax")


def _torch_dtype(dtype):
    import torch

    return {np.float32: torch.float32, np.float64: torch.float64, np.int32: torch.int32,
            np.int64: torch.int64, np.uint8: torch.uint8, np.bool_: torch.bool}[np.dtype(dtype).type]


def array_device(x):
    """The device of array ``x`` ("cpu" for numpy), as array creation functions take it."""
    if isinstance(x, (np.ndarray, np.generic)):
        return "cpu"
    import array_api_compat

    return array_api_compat.device(x)


def array_namespace(*arrays):
    """The array namespace kernels use for ``arrays``.

    numpy itself for numpy arrays (numpy >= 2.1 implements the array API, and importing
    array-api-compat's numpy wrapper costs tens of milliseconds at every start); array-api-compat's
    namespace for torch tensors and jax arrays.
    """
    if all(isinstance(a, (np.ndarray, np.generic)) for a in arrays):
        return np
    import array_api_compat

    return array_api_compat.array_namespace(*arrays)


def available_backends() -> list[str]:
    """Backends whose libraries are installed (imports nothing heavy)."""
    import importlib.util

    names = ["numpy"]
    if importlib.util.find_spec("torch") is not None and importlib.util.find_spec("array_api_compat"):
        names.append("torch")
    if importlib.util.find_spec("jax") is not None:
        names.append("jax")
    return names


@functools.lru_cache(maxsize=None)
def get_backend(name: str = "numpy", device: str = "cpu") -> Backend:
    """Select a backend and device.

    Raises:
        BackendUnavailable: the library is not installed (the message names the extra to
            install) or the device is not present.
    """
    if name not in BACKEND_NAMES:
        raise BackendUnavailable(f"--backend: unknown backend {name!r} (choose {', '.join(BACKEND_NAMES)})")
    if name == "numpy":
        if device != "cpu":
            raise BackendUnavailable(f"--device: the numpy backend runs on cpu only, not {device!r}")
        return Backend("numpy", "cpu", np)
    if name == "torch":
        try:
            import array_api_compat.torch as xp
            import torch
        except ImportError:
            raise BackendUnavailable(
                "--backend torch: torch is not installed (pip install 'lvlgpu[torch]')") from None
        if device.startswith("cuda") and not torch.cuda.is_available():
            raise BackendUnavailable(f"--device {device}: no CUDA device is available to torch")
        return Backend("torch", device, xp, torch.device(device))
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")  # never grab all GPU memory
    try:
        import jax
        import jax.numpy as jnp
    except ImportError:
        raise BackendUnavailable("--backend jax: jax is not installed (pip install 'lvlgpu[jax]')") from None
    platform = "gpu" if device.startswith("cuda") else "cpu"
    try:
        devices = jax.devices(platform)
    except RuntimeError:
        raise BackendUnavailable(f"--device {device}: jax has no {platform} device") from None
    idx = int(device.split(":")[1]) if ":" in device else 0
    if idx >= len(devices):
        raise BackendUnavailable(f"--device {device}: jax sees only {len(devices)} {platform} device(s)")
    return Backend("jax", device, jnp, devices[idx])
