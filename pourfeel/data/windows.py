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
    """

    def __init__(self, length: int, shape: tuple[int, ...]):
        if length < 1:
            raise ValueError(f"window length must be >= 1 sample, got {length}")
        self.length = int(length)
        self._shape = tuple(shape)
        self._d = int(np.prod(shape, dtype=np.int64))
        # Fast path: samples arriving in blocks of a size that divides the window (10 torque
        # samples per tick into 100) keep one sum per block: a push costs one block sum, in a
        # compiled kernel (pourfeel.sim.kernels.window_push) whose state is _st: next block
        # slot, blocks held, pushes since the exact re-sum.
        self._block = 0
        self._bsums: np.ndarray | None = None
        self._st = np.zeros(3, dtype=np.int64)
        self._buf = np.zeros((self.length, *shape))
        self._buf2 = self._buf.reshape(self.length, self._d)
        self._sum = np.zeros(shape)
        self._mean = np.zeros(self._d)
        self._pos = 0
        self._count = 0
        self._kernel = None

    def reset(self) -> None:
        """Forget every sample."""
        self._buf[:] = 0.0
        self._sum = np.zeros(self._shape)
        self._pos = 0
        self._count = 0
        self._block = 0
        self._bsums = None
        self._st[:] = 0

    @property
    def count(self) -> int:
        """Number of samples in the window (<= length)."""
        return int(self._st[1]) * self._block if self._block else self._count

    def push(self, block: np.ndarray) -> None:
        """Add samples, shape (n, *shape), oldest first."""
        n = block.shape[0]
        if n == 0:
            return
        if self._count == 0 and self._block == 0 and self.length % n == 0 and self.length > n:
            self._enter_block_mode(n)
        if self._block:
            if n == self._block:
                self._kernel(self._flat(block), self._bsums, self._buf2, self._sum.reshape(self._d), self._st,
                             self._mean)
                return
            self._leave_block_mode()
        # General path (odd block sizes): write into the ring, then sum the window afresh.
        if n >= self.length:
            self._buf[:] = block[-self.length :]
            self._pos = 0
            self._count = self.length
        else:
            end = self._pos + n
            if end <= self.length:
                self._buf[self._pos : end] = block
            else:
                k = self.length - self._pos
                self._buf[self._pos :] = block[:k]
                self._buf[: n - k] = block[k:]
            self._pos = end % self.length
            self._count = min(self.length, self._count + n)
        if self._count == self.length:
            self._sum = self._buf.sum(axis=0)
        else:  # not wrapped yet: the samples are buf[0:count]
            self._sum = self._buf[: self._count].sum(axis=0)

    def push_mean(self, block: np.ndarray) -> np.ndarray:
        """:meth:`push` then :meth:`mean`, flat (``prod(shape)``,); in block mode the mean is a
        buffer the next push overwrites (copy it to keep it)."""
        n = block.shape[0]
        if n and self._block == n:
            self._kernel(self._flat(block), self._bsums, self._buf2, self._sum.reshape(self._d), self._st,
                         self._mean)
            return self._mean
        self.push(block)
        return self.mean().reshape(self._d)

    def _flat(self, block: np.ndarray) -> np.ndarray:
        """The block as a C-contiguous (n, d) array of float64 or int16 (what the kernel takes)."""
        if block.dtype != np.float64 and block.dtype != np.int16:
            block = block.astype(np.float64)
        b = block.reshape(block.shape[0], self._d)
        return b if b.flags.c_contiguous else np.ascontiguousarray(b)

    def _enter_block_mode(self, n: int) -> None:
        from pourfeel.sim import kernels

        self._kernel = kernels.kernel("window_push")
        self._block = n
        self._bsums = np.zeros((self.length // n, self._d))
        self._sum = np.zeros(self._shape)
        self._st[:] = 0

    def _leave_block_mode(self) -> None:
        # Samples already sit in ring order in _buf; continue with the general path.
        self._count = int(self._st[1]) * self._block
        self._pos = (int(self._st[0]) * self._block) % self.length
        self._block = 0
        self._bsums = None

    def mean(self) -> np.ndarray:
        """Window mean, shape ``shape``; NaN where the window is still empty."""
        count = self.count
        if count == 0:
            return np.full(self._shape, np.nan)
        return self._sum / count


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
