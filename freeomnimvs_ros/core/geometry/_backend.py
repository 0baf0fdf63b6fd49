"""Tiny array-namespace shim so geometry code runs on numpy arrays and torch tensors alike."""

from __future__ import annotations

from typing import Any, Union

import numpy as np

try:  # torch is a dependency of the package, but geometry must not require it
    import torch
except ImportError:  # pragma: no cover - exercised only without torch
    torch = None  # type: ignore[assignment]

Array = Union[np.ndarray, "torch.Tensor"]


def is_torch(x: Any) -> bool:
    return torch is not None and isinstance(x, torch.Tensor)


class _NumpyOps:
    sqrt = staticmethod(np.sqrt)
    atan2 = staticmethod(np.arctan2)
    stack = staticmethod(lambda xs, dim=-1: np.stack(xs, axis=dim))
    where = staticmethod(np.where)
    abs = staticmethod(np.abs)
    isfinite = staticmethod(np.isfinite)
    sin = staticmethod(np.sin)
    cos = staticmethod(np.cos)

    @staticmethod
    def as_float(x: Any, like: Any) -> np.ndarray:
        return np.asarray(x, dtype=like.dtype if np.issubdtype(like.dtype, np.floating) else np.float64)


class _TorchOps:
    sqrt = staticmethod(lambda x: torch.sqrt(x))
    atan2 = staticmethod(lambda y, x: torch.atan2(y, x))
    stack = staticmethod(lambda xs, dim=-1: torch.stack(xs, dim=dim))
    where = staticmethod(lambda c, a, b: torch.where(c, a, b))
    abs = staticmethod(lambda x: torch.abs(x))
    isfinite = staticmethod(lambda x: torch.isfinite(x))
    sin = staticmethod(lambda x: torch.sin(x))
    cos = staticmethod(lambda x: torch.cos(x))

    @staticmethod
    def as_float(x: Any, like: Any) -> "torch.Tensor":
        dtype = like.dtype if like.is_floating_point() else torch.float64
        return torch.as_tensor(x, dtype=dtype, device=like.device)


def ops(x: Any) -> Any:
    """Return the op namespace matching ``x`` (numpy or torch)."""
    return _TorchOps if is_torch(x) else _NumpyOps


def to_float_array(x: Any) -> Array:
    """Floating-point view of ``x`` (numpy float64 unless already floating; tensors kept)."""
    if is_torch(x):
        return x if x.is_floating_point() else x.double()
    arr = np.asarray(x)
    return arr if np.issubdtype(arr.dtype, np.floating) else arr.astype(np.float64)


def polyval(coeffs: Any, x: Array) -> Array:
    """Evaluate sum_k coeffs[k] * x**k (increasing powers) with Horner's rule."""
    result = x * 0 + float(coeffs[-1])
    for c in reversed(list(coeffs)[:-1]):
        result = result * x + float(c)
    return result


def matvec(matrix: np.ndarray, points: Array) -> Array:
    """Apply a 3x3 numpy matrix to points (..., 3) of either backend."""
    if is_torch(points):
        m = torch.as_tensor(matrix, dtype=points.dtype, device=points.device)
        return points @ m.T
    return points @ np.asarray(matrix, dtype=points.dtype).T


def add_vec(points: Array, vec: np.ndarray) -> Array:
    if is_torch(points):
        return points + torch.as_tensor(vec, dtype=points.dtype, device=points.device)
    return points + np.asarray(vec, dtype=points.dtype)
