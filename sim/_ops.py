"""One code path for one trial and for a batch: the same arithmetic on Python floats (``FloatOps``,
``math``: fast for a single trial) or on numpy arrays of one batch shape (``ArrayOps``). The
plant and the PX4 stand-in pick one by their batch shape."""

from __future__ import annotations

import math

import numpy as np

from companion import frames
from companion.errors import ConfigError, field_error


class FloatOps:
    sin, cos, sqrt, tanh = staticmethod(math.sin), staticmethod(math.cos), staticmethod(math.sqrt), staticmethod(math.tanh)
    acos, asin = staticmethod(math.acos), staticmethod(math.asin)
    minimum, maximum = staticmethod(min), staticmethod(max)

    @staticmethod
    def pos(x):
        return x if x > 0.0 else 0.0

    @staticmethod
    def clip(x, lo, hi):
        return lo if x < lo else (hi if x > hi else x)

    @staticmethod
    def where(condition, a, b):
        return a if condition else b

    @staticmethod
    def max3(a, b, c):
        return max(a, b, c)

    @staticmethod
    def any(x) -> bool:
        return bool(x)

    @staticmethod
    def full(value, shape):
        return float(value)

    @staticmethod
    def components(value, shape, width: int) -> list:
        return np.asarray(value, dtype=float).reshape(width).tolist()

    @staticmethod
    def stack(shape, *components) -> np.ndarray:
        return np.array(components)


class ArrayOps:
    sin, cos, sqrt, tanh = staticmethod(np.sin), staticmethod(np.cos), staticmethod(np.sqrt), staticmethod(np.tanh)
    acos, asin = staticmethod(np.arccos), staticmethod(np.arcsin)
    minimum, maximum, where = staticmethod(np.minimum), staticmethod(np.maximum), staticmethod(np.where)

    @staticmethod
    def pos(x):
        return np.maximum(x, 0.0)

    @staticmethod
    def clip(x, lo, hi):
        return np.minimum(np.maximum(x, lo), hi)

    @staticmethod
    def max3(a, b, c):
        return np.maximum(np.maximum(a, b), c)

    @staticmethod
    def any(x) -> bool:
        return bool(np.any(x))

    @staticmethod
    def full(value, shape):
        """``value`` (a float, or an array over the batch) as a new array of the batch shape."""
        return np.full(shape, value, dtype=float)

    @staticmethod
    def components(value, shape, width: int) -> list:
        arr = np.broadcast_to(np.asarray(value, dtype=float), shape + (width,))
        return [arr[..., k] for k in range(width)]

    @staticmethod
    def stack(shape, *components) -> np.ndarray:
        return frames.stack_components(shape, *components)


def one_per_trial(name: str, value, shape: tuple[int, ...], kind: type | None = None, shared: bool = True) -> list:
    """``value`` as a list: ``[value]`` when it is one for every trial (None, a ``kind``, or no
    list or tuple; only if ``shared`` may a batch have one), else its entries, one per trial of the
    flattened batch ``shape``, each a ``kind`` when one is given."""
    count = math.prod(shape)
    if value is None or (isinstance(value, kind) if kind is not None else not isinstance(value, (list, tuple))):
        if shared or not shape:
            return [value]
        raise ConfigError(f"{name}: one given for a batch of {count}: must be one per trial")
    items = list(value)
    if not shape or len(items) != count:
        raise ConfigError(f"{name}: {len(items)} entries given: must be one or, for a batch, one per trial ({count})")
    for i, item in enumerate(items):
        if kind is not None and not isinstance(item, kind):
            raise field_error(f"{name}[{i}]", item, f"must be a {kind.__name__}")
    return items
