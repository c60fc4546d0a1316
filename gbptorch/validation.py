"""Argument checks shared by every layer (layer 0: imports no other gbptorch module).

Each helper takes the value and the name the user knows it by (``"sigma_hit"``,
``"filter.motion.alpha1"``) and either returns the value converted (a ``float``, an ``int``, a
``bool`` or a tensor) or raises an error whose message names the argument and shows the value:

- ``TypeError`` for the wrong kind of value (a string, ``None``, a bool where a number is
  expected, a non-bool where a bool is expected, an array of strings);
- ``ValueError`` for a value of the right kind outside its domain (NaN, infinity, out of range,
  a non-integer where an integer is expected, the wrong shape).

They run once per constructor or API call, never per element in an inner loop.

Example:
    >>> number(0.2, "sigma_hit", low=0, low_open=True)
    0.2
    >>> number("abc", "sigma_hit")
    Traceback (most recent call last):
    ...
    TypeError: sigma_hit must be a finite number, got 'abc'
    >>> integer(1.5, "samples", low=1)
    Traceback (most recent call last):
    ...
    ValueError: samples must be an integer >= 1, got 1.5
"""

from __future__ import annotations

import math
import numbers
from typing import Any, Optional, Sequence

import numpy as np
import torch
from torch import Tensor

__all__ = ["number", "optional_number", "integer", "boolean", "tensor", "check_finite", "dtype_of", "device_of"]


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _scalar(value: Any) -> Any:
    """A 0-d tensor or numpy array as a Python scalar (other values unchanged)."""
    if isinstance(value, Tensor) and value.dim() == 0:
        return value.item()
    if isinstance(value, np.ndarray) and value.ndim == 0:
        return value.item()
    if isinstance(value, np.generic):
        return value.item()
    return value


def _domain(low, high, low_open, high_open) -> str:
    parts = []
    if low is not None:
        parts.append(f"{'>' if low_open else '>='} {low:g}" if isinstance(low, float) else
                     f"{'>' if low_open else '>='} {low}")
    if high is not None:
        parts.append(f"{'<' if high_open else '<='} {high:g}" if isinstance(high, float) else
                     f"{'<' if high_open else '<='} {high}")
    return " and ".join(parts)


def number(value: Any, name: str, *, low: Optional[float] = None, high: Optional[float] = None,
           low_open: bool = False, high_open: bool = False, finite: bool = True) -> float:
    """``value`` as a ``float``, checked to be a real number (not a bool or a string), finite
    (unless ``finite=False``, which still rejects NaN) and within ``[low, high]`` (open ends with
    ``low_open`` / ``high_open``).

    Raises:
        TypeError: ``value`` is not a real number.
        ValueError: it is NaN, infinite (with ``finite``) or out of range.
    """
    kind = "a finite number" if finite else "a number"
    v = _scalar(value)
    if isinstance(v, bool) or not isinstance(v, numbers.Real):
        raise TypeError(f"{name} must be {kind}, got {_show(value)}")
    v = float(v)
    if math.isnan(v) or (finite and math.isinf(v)):
        raise ValueError(f"{name} must be {kind}, got {v}")
    bad = ((low is not None and (v <= low if low_open else v < low)) or
           (high is not None and (v >= high if high_open else v > high)))
    if bad:
        raise ValueError(f"{name} must be {kind} {_domain(low, high, low_open, high_open)}, got {v:g}")
    return v


def positive_numbers(value: Any, name: str, length: int, units: str = "") -> tuple[float, ...]:
    """``value`` as ``length`` finite numbers > 0 (e.g. a pose std ``(sx, sy, stheta)``);
    ``ValueError`` naming ``name`` (and ``units``, e.g. ``" (m, m, rad)"``) otherwise."""
    try:
        out = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be {length} numbers{units}, got {value!r}") from None
    if len(out) != length or not all(math.isfinite(v) and v > 0 for v in out):
        raise ValueError(f"{name} must be {length} finite numbers > 0{units}, got {value!r}")
    return out


def optional_number(value: Any, name: str, **kwargs) -> Optional[float]:
    """:func:`number`, or ``None`` for ``None``."""
    return None if value is None else number(value, name, **kwargs)


def integer(value: Any, name: str, *, low: Optional[int] = None, high: Optional[int] = None) -> int:
    """``value`` as an ``int``: an integer, or a float with an integral value (``2.0``); a bool,
    a string, NaN or ``1.5`` is rejected. Checked to lie in ``[low, high]``.

    Raises:
        TypeError: ``value`` is not a number (or is a bool).
        ValueError: it is not integral, or is out of range.
    """
    kind = "an integer" + (f" {_domain(low, high, False, False)}" if low is not None or high is not None else "")
    v = _scalar(value)
    if isinstance(v, bool) or not isinstance(v, numbers.Real):
        raise TypeError(f"{name} must be {kind}, got {_show(value)}")
    if not isinstance(v, numbers.Integral):
        f = float(v)
        if not (math.isfinite(f) and f.is_integer()):
            raise ValueError(f"{name} must be {kind}, got {f}")
        v = int(f)
    v = int(v)
    if (low is not None and v < low) or (high is not None and v > high):
        raise ValueError(f"{name} must be {kind}, got {v}")
    return v


def boolean(value: Any, name: str) -> bool:
    """``value`` as a ``bool``: ``True`` / ``False`` (also numpy / 0-d tensor bools). Strings,
    numbers and ``None`` are rejected (``"false"`` would otherwise read as true).

    Raises:
        TypeError: ``value`` is not a bool.
    """
    v = _scalar(value)
    if not isinstance(v, bool):
        raise TypeError(f"{name} must be true or false, got {_show(value)}")
    return v


def tensor(value: Any, name: str, *, shape: Optional[Sequence[int]] = None, dtype: Optional[torch.dtype] = None,
           device=None, finite: bool = True) -> Tensor:
    """``value`` (a tensor, numpy array, list or number) as a real floating-point tensor of
    ``dtype`` (default: float32 for non-tensors and non-float tensors; floats keep theirs),
    checked to have ``shape`` (``-1`` matches any size) and finite entries (with ``finite``).

    Raises:
        TypeError: ``value`` is not an array of real numbers (strings, bools, complex numbers,
            objects).
        ValueError: it is ragged, has the wrong shape, or holds NaN / infinity.
    """
    if isinstance(value, Tensor):
        t = value
    else:
        try:
            arr = np.asarray(value)
        except (ValueError, TypeError) as exc:
            raise ValueError(f"{name} must be a rectangular array of numbers: {exc}") from None
        if arr.dtype.kind not in "iuf":
            raise TypeError(f"{name} must be an array of real numbers, got {_show(value)}")
        t = torch.as_tensor(np.ascontiguousarray(arr) if arr.ndim else arr)  # (ascontiguousarray makes 0-d 1-d)
    if t.dtype == torch.bool or t.is_complex():
        raise TypeError(f"{name} must be real numbers, got dtype {t.dtype}")
    if dtype is not None:
        t = t.to(dtype=dtype)
    elif not t.is_floating_point():
        t = t.to(torch.float32)
    elif not isinstance(value, Tensor) and t.dtype != torch.float32:
        t = t.to(torch.float32)
    if device is not None:
        t = t.to(device)
    if shape is not None:
        shape = tuple(shape)
        if t.dim() != len(shape) or any(s != -1 and s != n for s, n in zip(shape, t.shape)):
            want = "(" + ", ".join("N" if s == -1 else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
            raise ValueError(f"{name} must have shape {want}, got {tuple(t.shape)}")
    if finite and t.numel() and not bool(torch.isfinite(t).all()):
        shown = t.tolist() if t.numel() <= 12 else f"{int((~torch.isfinite(t)).sum())} non-finite entries"
        raise ValueError(f"{name} must be finite, got {shown}")
    return t


def check_finite(t: Tensor, name: str) -> None:
    """Raise ``ValueError`` naming ``name`` when ``t`` holds NaN or infinity (one reduction)."""
    if t.numel() and not bool(torch.isfinite(t).all()):
        bad = ~torch.isfinite(t)
        if t.dim() >= 2:
            i = int(bad.reshape(t.shape[0], -1).any(-1).nonzero()[0, 0])
            raise ValueError(f"{name} must be finite: entry {i} is {t[i].tolist()}")
        i = int(bad.reshape(-1).nonzero()[0, 0])
        raise ValueError(f"{name} must be finite: entry {i} is {float(t.reshape(-1)[i])}")


_DTYPES = {"float32": torch.float32, "float64": torch.float64, "float": torch.float32, "double": torch.float64}


def dtype_of(value: Any, name: str = "dtype") -> torch.dtype:
    """``value`` (``torch.float32`` / ``torch.float64`` or their names) as a floating dtype.

    Raises:
        ValueError: anything else (integer, half, complex dtypes or unknown names).
    """
    if isinstance(value, str):
        key = value.lower().removeprefix("torch.")
        if key in _DTYPES:
            return _DTYPES[key]
    elif value in (torch.float32, torch.float64):
        return value
    raise ValueError(f"{name} must be torch.float32 or torch.float64, got {_show(value)}")


def device_of(value: Any, name: str = "device") -> Optional[torch.device]:
    """``value`` (``None``, a :class:`torch.device` or a device string such as ``"cpu"`` or
    ``"cuda:0"``) as a device.

    Raises:
        ValueError: an unknown device string.
        TypeError: not a device, a string or ``None``.
    """
    if value is None or isinstance(value, torch.device):
        return value
    if not isinstance(value, str):
        raise TypeError(f"{name} must be a torch.device or a device string such as 'cpu' or 'cuda', "
                        f"got {_show(value)}")
    try:
        return torch.device(value)
    except RuntimeError as exc:
        raise ValueError(f"{name} must be a device such as 'cpu' or 'cuda:0', got {value!r} ({exc})") from None
