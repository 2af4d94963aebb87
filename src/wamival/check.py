"""The one shape- and value-check helper used at public boundaries.

Every public function that takes an array checks it here, so a wrong input fails at the boundary with
a ``ValueError`` that names the argument, what was expected and what was given, instead of deep inside
OpenCV or PyTorch.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["check_array", "check_image"]


def check_array(
    value: object,
    name: str,
    *,
    shape: Sequence[int | None] | None = None,
    ndim: int | Sequence[int] | None = None,
    dtype: type | np.dtype | Sequence[type | np.dtype] | None = None,
    finite: bool = False,
    low: float | None = None,
    high: float | None = None,
) -> np.ndarray:
    """Check ``value`` and return it as an ndarray.

    Parameters
    ----------
    value : array_like
        The argument to check.
    name : str
        The argument's name, used in the error message.
    shape : sequence of int or None, optional
        Expected shape; ``None`` entries match any length. Implies ``ndim``.
    ndim : int or sequence of int, optional
        Allowed numbers of dimensions.
    dtype : dtype or sequence of dtypes, optional
        Allowed dtypes (exact match after ``np.dtype``).
    finite : bool
        Require every element to be finite.
    low, high : float, optional
        Inclusive bounds on every element.

    Raises
    ------
    ValueError
        When any check fails; the message names ``name`` and the expectation.
    """
    arr = np.asarray(value)
    if shape is not None:
        mismatch = arr.ndim != len(shape) or any(
            s is not None and s != a for s, a in zip(shape, arr.shape, strict=True)
        )
        if mismatch:
            dims = ["*" if s is None else str(s) for s in shape]
            want = "(" + ", ".join(dims) + ("," if len(dims) == 1 else "") + ")"  # as numpy writes shapes
            raise ValueError(f"{name} must have shape {want}, got {arr.shape}")
    if ndim is not None:
        allowed = (ndim,) if isinstance(ndim, int) else tuple(ndim)
        if arr.ndim not in allowed:
            dims = " or ".join(map(str, allowed))
            raise ValueError(f"{name} must have {dims} dimensions, got shape {arr.shape}")
    if dtype is not None:
        allowed_dt = (
            (np.dtype(dtype),)
            if isinstance(dtype, (type, np.dtype, str))
            else tuple(np.dtype(d) for d in dtype)
        )
        if arr.dtype not in allowed_dt:
            names = " or ".join(str(d) for d in allowed_dt)
            raise ValueError(f"{name} must have dtype {names}, got {arr.dtype}")
    if finite and arr.size and not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got NaN or infinity")
    if low is not None and arr.size and np.min(arr) < low:
        raise ValueError(f"{name} must be >= {low}, got minimum {np.min(arr)}")
    if high is not None and arr.size and np.max(arr) > high:
        raise ValueError(f"{name} must be <= {high}, got maximum {np.max(arr)}")
    return arr


def check_image(value: object, name: str = "image") -> np.ndarray:
    """Check a grey-level frame: ndarray of shape (H, W), dtype uint8, H and W at least 1."""
    arr = check_array(value, name, ndim=2, dtype=np.uint8)
    if arr.shape[0] < 1 or arr.shape[1] < 1:
        raise ValueError(f"{name} must be non-empty, got shape {arr.shape}")
    return arr
