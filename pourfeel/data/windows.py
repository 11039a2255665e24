"""Sliding-window means and baselines over sensor sample blocks.

The paper logs joint torques and tactile signals as the mean over the last 100 ms (100 samples
at 1 kHz, 10 at 100 Hz), and subtracts a 1 s baseline mean taken before the tilt. Samples arrive
in blocks (one block per control tick), so the window is a ring buffer with a running sum:
O(block) work per tick, independent of the window length.
"""

from __future__ import annotations

import numpy as np


class RollingMean:
    """Mean of the last ``length`` samples of a vector signal.

    Args:
        length: window length in samples (e.g. 100 for 100 ms at 1 kHz).
        shape: shape of one sample (e.g. (7,) for joint torques, (2, 19) for BioTacs).

    Both paths below are compiled kernels (:func:`pourfeel.sim.kernels.window_push`,
    :func:`~pourfeel.sim.kernels.ring_push`) doing numpy's arithmetic of the same steps.
    """

    def __init__(self, length: int, shape: tuple[int, ...]):
        if length < 1:
            raise ValueError(f"window length must be >= 1 sample, got {length}")
        from pourfeel.sim import kernels

        self.length = int(length)
        self._shape = tuple(shape)
        self._d = int(np.prod(shape, dtype=np.int64))
        # Fast path: samples arriving in blocks of a size that divides the window (10 torque
        # samples per tick into 100) keep one sum per block: a push costs one block sum.
        # State (_st): next block slot, blocks held, pushes since the exact re-sum (block mode);
        # next ring position, samples held (the general path).
        self._block = 0
        self._bsums: np.ndarray | None = None
        self._st = np.zeros(5, dtype=np.int64)
        self._buf = np.zeros((self.length, *shape))
        self._buf2 = self._buf.reshape(self.length, self._d)
        self._sum = np.zeros(self._d)
        self._mean = np.zeros(self._d)
        self._block_kernel = kernels.kernel("window_push")
        self._ring_kernel = kernels.kernel("ring_push")

    def reset(self) -> None:
        """Forget every sample."""
        self._buf[:] = 0.0
        self._sum[:] = 0.0
        self._st[:] = 0
        self._block = 0
        self._bsums = None

    @property
    def count(self) -> int:
        """Number of samples in the window (<= length)."""
        return int(self._st[1]) * self._block if self._block else int(self._st[4])

    def push(self, block: np.ndarray) -> None:
        """Add samples, shape (n, *shape), oldest first."""
        self.push_mean(block)

    def push_mean(self, block: np.ndarray) -> np.ndarray:
        """:meth:`push`, then the window mean, flat (``prod(shape)``,): a buffer that the next
        push overwrites (copy it to keep it); NaN while the window is empty."""
        n = block.shape[0]
        if n == 0:
            return self._mean if self.count else np.full(self._d, np.nan)
        if self._block == n:
            self._block_kernel(self._flat(block), self._bsums, self._buf2, self._sum, self._st, self._mean)
            return self._mean
        if self._block:  # an odd-sized block: the samples already sit in ring order in _buf
            self._st[3] = (int(self._st[0]) * self._block) % self.length
            self._st[4] = int(self._st[1]) * self._block
            self._block = 0
            self._bsums = None
        elif self._st[4] == 0 and self.length % n == 0 and self.length > n:
            self._block = n
            self._bsums = np.zeros((self.length // n, self._d))
            self._sum[:] = 0.0
            self._st[:3] = 0
            self._block_kernel(self._flat(block), self._bsums, self._buf2, self._sum, self._st, self._mean)
            return self._mean
        self._ring_kernel(self._flat(block), self._buf2, self._sum, self._st, self._mean)
        return self._mean

    def _flat(self, block: np.ndarray) -> np.ndarray:
        """The block as a C-contiguous (n, d) array of float64 or int16 (what the kernels take)."""
        if block.dtype != np.float64 and block.dtype != np.int16:
            block = block.astype(np.float64)
        b = block.reshape(block.shape[0], self._d)
        return b if b.flags.c_contiguous else np.ascontiguousarray(b)

    def mean(self) -> np.ndarray:
        """Window mean, shape ``shape``; NaN where the window is still empty."""
        count = self.count
        if count == 0:
            return np.full(self._shape, np.nan)
        return (self._sum / count).reshape(self._shape)


class Baseline:
    """Mean of every sample pushed between :meth:`start` and :meth:`freeze` (the paper's 1 s baseline)."""

    def __init__(self, shape: tuple[int, ...]):
        self._sum = np.zeros(shape)
        self._n = 0
        self._frozen: np.ndarray | None = None

    def push(self, block: np.ndarray) -> None:
        """Accumulate samples, shape (n, *shape), unless frozen."""
        if self._frozen is None and block.shape[0]:
            self._sum += block.sum(axis=0)
            self._n += block.shape[0]

    def freeze(self) -> np.ndarray:
        """Fix and return the baseline mean."""
        if self._n == 0:
            raise ValueError("baseline has no samples; push samples before freezing it")
        self._frozen = self._sum / self._n
        return self._frozen

    @property
    def value(self) -> np.ndarray:
        """The frozen baseline."""
        if self._frozen is None:
            raise ValueError("baseline is not frozen yet")
        return self._frozen

    @property
    def frozen(self) -> bool:
        return self._frozen is not None
