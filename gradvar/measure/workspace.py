"""Named scratch buffers kept across the chunks of a stream.

The gradient stream works on megabyte tensors that die every chunk. Fresh ones are fresh
memory: while the stream runs, glibc serves such blocks by mmap
(:func:`gradvar.measure.gradients.large_blocks_mapped`), so each one page-faults in full, and
at the default sizes those faults cost more than the arithmetic. A :class:`Workspace` hands
out the same buffer for the same name every time instead.
"""

from __future__ import annotations

import math

import torch


class Workspace:
    """Buffers by name, each grown to the largest size asked for; contents are undefined."""

    def __init__(self, device: torch.device | str = "cpu") -> None:
        self._buffers: dict[str, torch.Tensor] = {}
        self.device = torch.device(device)

    def get(
        self,
        name: str,
        shape: tuple[int, ...],
        dtype: torch.dtype,
        zero: bool = False,
        device: torch.device | None = None,
    ) -> torch.Tensor:
        """A ``shape`` view of buffer ``name`` (zeroed if ``zero``) on ``device`` (default: the
        workspace's); a later call with the same name returns the same memory, so the caller
        must be done with the earlier view."""
        device = self.device if device is None else device
        size = math.prod(shape)
        buf = self._buffers.get(name)
        if buf is None or buf.numel() < size or buf.dtype != dtype or buf.device != device:
            buf = torch.empty(size, dtype=dtype, device=device)
            self._buffers[name] = buf
        view = buf[:size].view(shape)
        return view.zero_() if zero else view

    def like(self, name: str, shape: tuple[int, ...], like: torch.Tensor) -> torch.Tensor:
        """:meth:`get` with ``like``'s dtype and device."""
        return self.get(name, shape, like.dtype, device=like.device)
