"""Typed, shape-checked numpy fields for pydantic message models.

``Array("<f8", ("P", 17, 3))`` declares a float64 field of shape (P, 17, 3):
integers are fixed sizes, strings are dimensions shared across the fields of
one message. Float arrays must be finite.

The checks run in one pass over all of a message's arrays
(:meth:`schemas.messages.Message._check_arrays`, a ``before`` validator)
rather than as one pydantic validator call per field: the codec's hot path.
On the wire (validation context ``{"wire": True}``) the dtype must match
exactly; when a producer builds a message in code, values (lists too) are converted to the declared dtype if numpy can do
so without changing kind.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from operator import itemgetter
from typing import Annotated, Any

import numpy as np
from pydantic import GetCoreSchemaHandler
from pydantic_core import core_schema

Dim = int | str


def all_finite(values: np.ndarray) -> bool:
    """Whether a float array holds no NaN or infinity.

    x . x is finite iff every x_i is, unless it overflows (|x_i| > ~1e154 in
    float64, ~1e19 in float32, far outside any physical quantity here): only
    then look element by element. One BLAS dot: a third of the cost of
    ``np.isfinite(x).all()``, and it stays silent on NaN and infinity.
    """
    flat = values.reshape(-1)
    return math.isfinite(np.dot(flat, flat)) or bool(np.isfinite(flat).all())


def run_finite(block: bytes, dtype: np.dtype, start: int, count: int) -> bool:
    """Whether the ``count`` little-endian floats of ``dtype`` (``<f4`` or
    ``<f8``) at byte ``start`` of ``block`` hold no NaN or infinity.

    A float is NaN or infinite iff its exponent bits are all ones. Its last
    byte holds the sign and the top 7 exponent bits, so that byte is 0x7F or
    0xFF for every NaN and infinity, and for a finite value only when
    |x| >= 2**1009 (float64) or 2**127 (float32). So when the strided slice
    of last bytes (one C loop, no numpy) has neither byte, every value is
    finite; otherwise ``np.isfinite`` decides.
    """
    size = dtype.itemsize
    top = block[start + size - 1 : start + count * size : size]
    return not (0x7F in top or 0xFF in top) or bool(np.isfinite(np.ndarray((count,), dtype, block, start)).all())


@dataclass(frozen=True)
class ArraySpec:
    dtype: np.dtype
    shape: tuple[Dim, ...]
    fixed_sizes: tuple[int, ...] = field(init=False)
    fixed_of: Any = field(init=False)  # shape -> its fixed-size axes, as a tuple
    is_float: bool = field(init=False)

    def __post_init__(self) -> None:
        axes = [a for a, n in enumerate(self.shape) if isinstance(n, int)]
        object.__setattr__(self, "fixed_sizes", tuple(self.shape[a] for a in axes))
        getter = (lambda shape: ()) if not axes else itemgetter(*axes)
        if len(axes) == 1:
            getter = (lambda g: (lambda shape: (g(shape),)))(getter)
        object.__setattr__(self, "fixed_of", getter)
        object.__setattr__(self, "is_float", self.dtype.kind == "f")

    def __get_pydantic_core_schema__(self, source: Any, handler: GetCoreSchemaHandler) -> core_schema.CoreSchema:
        # Checked by the message's `before` validator, all arrays in one pass.
        return core_schema.any_schema()

    def check(self, value: Any, wire: bool) -> np.ndarray:
        """The value as an array of this spec; ValueError saying what is wrong."""
        if type(value) is not np.ndarray or value.dtype != self.dtype:
            value = self._convert(value, wire)
        shape = value.shape
        if len(shape) != len(self.shape) or self.fixed_of(shape) != self.fixed_sizes:
            raise ValueError(f"shape {shape}, expected {self.describe_shape()}")
        if self.is_float and not all_finite(value):
            raise ValueError("contains NaN or infinity")
        return value

    def _convert(self, value: Any, wire: bool) -> np.ndarray:
        if not isinstance(value, np.ndarray):
            if wire:
                raise ValueError(f"expected an array {self.describe()}, got {type(value).__name__}")
            try:
                return np.asarray(value, dtype=self.dtype)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"cannot make an array {self.describe()}: {exc}") from None
        if value.dtype == self.dtype:
            return value
        if wire or not np.can_cast(value.dtype, self.dtype, casting="same_kind"):
            raise ValueError(f"dtype {value.dtype}, expected {self.dtype}")
        return value.astype(self.dtype)

    def describe_shape(self) -> str:
        return "(" + ", ".join(str(d) for d in self.shape) + ("," if len(self.shape) == 1 else "") + ")"

    def describe(self) -> str:
        return f"of dtype {self.dtype} and shape {self.describe_shape()}"


def Array(dtype: str, shape: tuple[Dim, ...]) -> Any:
    """An annotated numpy field type (see module docstring)."""
    return Annotated[np.ndarray, ArraySpec(np.dtype(dtype), tuple(shape))]
