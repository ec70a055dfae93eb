"""Arrays carved out of one block of device memory, with their gradients carved out of a second block.

A taped horizon holds a few hundred arrays (every step's scratch, every state). Zeroing them one by one costs one
memset each, and on a GPU each is a graph node of a few microseconds, more than the kernels of a small step. An
``Arena`` puts them side by side, so one memset zeroes all the data (the neighbour sums of a whole horizon) and one
memset zeroes all the gradients (``Tape.zero`` of a whole horizon).

Sizes are declared first (``ArenaLayout``), so that the block is allocated once and every view stays valid.
"""

from __future__ import annotations

import warp as wp

ALIGNMENT = 256
"""Byte alignment of every array in an arena (a whole number of 128-byte cache lines)."""


def _count(shape) -> int:
    shape = (shape,) if isinstance(shape, int) else tuple(shape)
    n = 1
    for d in shape:
        n *= int(d)
    return n


def _nbytes(count: int, dtype) -> int:
    size = int(count) * wp.types.type_size_in_bytes(dtype)
    return -(-size // ALIGNMENT) * ALIGNMENT


class ArenaLayout:
    """Bytes an arena needs: add every array's element count and dtype before building it."""

    def __init__(self):
        self.nbytes = 0

    def add(self, shape, dtype) -> None:
        self.nbytes += _nbytes(_count(shape), dtype)


class Arena:
    """A bump allocator over one data block and (if ``requires_grad``) one gradient block of the same size."""

    def __init__(self, nbytes: int, device, requires_grad: bool):
        self.device = wp.get_device(device)
        self.requires_grad = bool(requires_grad)
        self.nbytes = max(int(nbytes), ALIGNMENT)
        self._data = wp.zeros(self.nbytes, dtype=wp.uint8, device=self.device)
        self._grad = wp.zeros(self.nbytes, dtype=wp.uint8, device=self.device) if self.requires_grad else None
        self._offset = 0

    @property
    def used(self) -> int:
        """Bytes handed out so far."""
        return self._offset

    def array(self, shape, dtype) -> wp.array:
        """A zeroed array of ``shape`` (an int or a tuple), with a gradient in the gradient block if the arena has
        one."""
        shape = (int(shape),) if isinstance(shape, int) else tuple(int(d) for d in shape)
        size = _nbytes(_count(shape), dtype)
        if self._offset + size > self.nbytes:
            raise RuntimeError(
                f"Arena: an array of shape {shape} does not fit ({self._offset} of {self.nbytes} bytes used); "
                "the layout that sized this arena is missing an array"
            )
        off = self._offset
        self._offset += size
        a = wp.array(ptr=self._data.ptr + off, dtype=dtype, shape=shape, device=self.device)
        a._ref = self._data  # keeps the block alive as long as the view
        if self._grad is not None:
            g = wp.array(ptr=self._grad.ptr + off, dtype=dtype, shape=shape, device=self.device)
            g._ref = self._grad
            a.grad = g
        return a

    def zero_(self) -> None:
        """Zero every array of the arena (one memset)."""
        self._data.zero_()

    def zero_grad_(self) -> None:
        """Zero every gradient of the arena (one memset)."""
        if self._grad is not None:
            self._grad.zero_()

    def holds_grad(self, grad: wp.array) -> bool:
        """Whether ``grad`` lies inside this arena's gradient block."""
        if self._grad is None or grad is None:
            return False
        lo = self._grad.ptr
        return lo <= grad.ptr and grad.ptr + grad.capacity <= lo + self.nbytes


def stacked(arrays: list[wp.array]) -> wp.array:
    """The arrays of a list as one array with a leading dimension, a view (no copy): they must have one shape and
    dtype and lie one after the other at one stride, as an arena hands out the copies of a scratch array (a kernel
    that runs every solver iteration takes the iterations' arrays so). Gradients are not stacked."""
    first = arrays[0]
    stride = arrays[1].ptr - first.ptr if len(arrays) > 1 else _nbytes(first.size, first.dtype)
    for k, a in enumerate(arrays):
        if a.shape != first.shape or a.dtype != first.dtype or not a.is_contiguous or \
                a.ptr != first.ptr + k * stride or a.device != first.device:
            raise ValueError("stacked: the arrays do not lie one after the other at one stride "
                             f"(array {k}: shape {a.shape}, dtype {a.dtype}, offset {a.ptr - first.ptr} bytes)")
    view = wp.array(ptr=first.ptr, dtype=first.dtype, shape=(len(arrays), *first.shape),
                    strides=(stride, *first.strides), device=first.device)
    view._ref = list(arrays)  # keeps the arrays' memory alive as long as the view
    return view
