"""Observation and action spaces: shape, dtype and bounds, as Gymnasium's spaces describe them.

sample(rng) draws from a loca.Rng (never from NumPy's or Python's generators), so sampling is
reproducible like everything else in the package.
"""

import numpy as np

__all__ = ["Box", "Discrete", "MultiDiscrete", "batch"]


def _is_integer(x):
    return isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_))


class Discrete:
    """The integers start, start + 1, ..., start + n - 1."""

    def __init__(self, n, start=0):
        if not _is_integer(n) or n < 1:
            raise ValueError(f"Discrete: n must be a positive integer, got {n!r}")
        self.n = int(n)
        self.start = int(start)
        self.shape = ()
        self.dtype = np.dtype(np.int64)

    def contains(self, x):
        if isinstance(x, np.ndarray) and x.shape == () and np.issubdtype(x.dtype, np.integer):
            x = int(x)
        return _is_integer(x) and self.start <= x < self.start + self.n

    __contains__ = contains

    def sample(self, rng):
        return self.start + rng.integer(self.n)

    def __eq__(self, other):
        return isinstance(other, Discrete) and (self.n, self.start) == (other.n, other.start)

    def __repr__(self):
        return f"Discrete({self.n})" if self.start == 0 else f"Discrete({self.n}, start={self.start})"


class MultiDiscrete:
    """Arrays x with 0 <= x[i] < nvec[i] (a batch of Discrete spaces)."""

    def __init__(self, nvec):
        self.nvec = np.asarray(nvec, dtype=np.int64)
        if self.nvec.size == 0 or np.any(self.nvec < 1):
            raise ValueError(f"MultiDiscrete: nvec must hold positive integers, got {nvec!r}")
        self.shape = self.nvec.shape
        self.dtype = np.dtype(np.int64)

    def contains(self, x):
        x = np.asarray(x)
        return (x.shape == self.shape and np.issubdtype(x.dtype, np.integer)
                and bool(np.all((x >= 0) & (x < self.nvec))))

    __contains__ = contains

    def sample(self, rng):
        return np.array([rng.integer(int(n)) for n in self.nvec.flat], dtype=np.int64).reshape(self.shape)

    def __eq__(self, other):
        return isinstance(other, MultiDiscrete) and np.array_equal(self.nvec, other.nvec)

    def __repr__(self):
        return f"MultiDiscrete({self.nvec.tolist()})"


class Box:
    """Arrays of `shape` and `dtype` with low <= x <= high elementwise (bounds may be infinite)."""

    def __init__(self, low, high, shape=None, dtype=np.float64):
        self.dtype = np.dtype(dtype)
        if shape is None:
            shape = np.broadcast(np.asarray(low), np.asarray(high)).shape
        self.shape = tuple(int(d) for d in shape)
        self.low = np.broadcast_to(np.asarray(low, dtype=np.float64), self.shape).astype(self.dtype)
        self.high = np.broadcast_to(np.asarray(high, dtype=np.float64), self.shape).astype(self.dtype)
        if np.any(self.low > self.high):
            raise ValueError("Box: low must not exceed high")

    def contains(self, x):
        x = np.asarray(x)
        return (x.shape == self.shape and np.can_cast(x.dtype, self.dtype)
                and bool(np.all((x >= self.low) & (x <= self.high))))

    __contains__ = contains

    def sample(self, rng):
        """Uniform where both bounds are finite (integers: each value equally likely); a standard
        normal draw where both are infinite, shifted from the bound where one is."""
        out = np.empty(self.shape, dtype=self.dtype)
        integral = np.issubdtype(self.dtype, np.integer)
        for i in np.ndindex(self.shape):
            lo, hi = float(self.low[i]), float(self.high[i])
            if integral:
                out[i] = int(lo) + rng.integer(int(hi) - int(lo) + 1)
            elif np.isfinite(lo) and np.isfinite(hi):
                out[i] = rng.uniform(lo, hi)
            elif np.isfinite(lo):
                out[i] = lo + abs(rng.normal())
            elif np.isfinite(hi):
                out[i] = hi - abs(rng.normal())
            else:
                out[i] = rng.normal()
        return out

    def __eq__(self, other):
        return (isinstance(other, Box) and self.shape == other.shape and self.dtype == other.dtype
                and np.array_equal(self.low, other.low) and np.array_equal(self.high, other.high))

    def __repr__(self):
        lo = self.low.flat[0] if np.all(self.low == self.low.flat[0]) else self.low.tolist()
        hi = self.high.flat[0] if np.all(self.high == self.high.flat[0]) else self.high.tolist()
        return f"Box({lo}, {hi}, {self.shape}, {self.dtype})"


def batch(space, n):
    """The space of n stacked samples of `space` (what a vector environment observes or takes)."""
    if isinstance(space, Discrete):
        if space.start != 0:
            raise ValueError("batch: only Discrete spaces that start at 0")
        return MultiDiscrete(np.full(n, space.n))
    if isinstance(space, Box):
        return Box(np.broadcast_to(space.low, (n,) + space.shape), np.broadcast_to(space.high, (n,) + space.shape),
                   (n,) + space.shape, space.dtype)
    raise TypeError(f"batch: cannot batch {space!r}")
