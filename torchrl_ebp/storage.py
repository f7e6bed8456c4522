"""A ``LazyTensorStorage`` whose batched reads gather rows with ``index_select``.

Why it exists: TorchRL's ``TensorStorage.get`` reads a batch as ``storage_td[index]``, which
indexes every leaf with advanced indexing (``tensor[index]``) and builds the result through
tensordict's generic ``__getitem__``. On CPU, for the flat ``[N]`` frames of a replay buffer and
a 1-D long index, ``tensor.index_select(0, index)`` copies whole rows and is about 3× faster at
batch 4096, and skipping the generic indexing saves a fixed cost per leaf at batch 256
(``benchmarks/sampler_throughput.py`` measures both storages). Everything else (writes,
checkpoints, ``len``, other index types) is the stock storage's.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyTensorStorage

from torchrl_ebp._compat import new_tensordict, plain_leaves, storage_is_full, storage_table

__all__ = ["IndexSelectStorage"]


def gather_rows(table: TensorDictBase, index: torch.Tensor) -> TensorDict | None:
    """``table`` ``[N]`` read at ``index`` ``[B]`` (long, in ``[0, N)``): a new ``[B]`` TensorDict.

    One ``index_select`` per leaf, nested tensordicts rebuilt as plain TensorDicts. Returns
    ``None`` when ``table`` holds anything else than plain tensors and TensorDicts (non-tensor
    data, memory-mapped or lazy-stacked leaves, dim names): the caller then reads it the stock way.
    """
    if type(table) is not TensorDict:
        return None
    leaves, named = plain_leaves(table)
    if named:
        return None
    out = {}
    for key, value in leaves:
        if type(value) is torch.Tensor:
            out[key] = value.index_select(0, index)
        else:
            value = gather_rows(value, index)
            if value is None:
                return None
            out[key] = value
    return new_tensordict(out, index.shape, table.device)


class IndexSelectStorage(LazyTensorStorage):
    """``LazyTensorStorage`` that reads flat batches with ``index_select`` (module doc: why).

    A drop-in for ``LazyTensorStorage(max_size, device=...)``, with the same arguments,
    checkpoints and errors. A read by a 1-D long tensor (what every sampler returns) gathers
    each leaf with ``index_select``; a read by anything else (an int, a slice, a tuple of
    indices for ``ndim > 1``), or of data other than plain tensors, goes to the stock
    ``get``. On CPU the index is checked first (one ``aminmax``), and negative or out-of-range
    indices go to the stock ``get`` too, which wraps or raises exactly as before. On CUDA the
    fast read is only used once the storage is full (no host sync to check the index; an
    index outside ``[0, N)`` is then a device-side error) and negative indices are wrapped.
    """

    def get(self, index):
        table = storage_table(self)
        if (
            type(index) is not torch.Tensor
            or index.ndim != 1
            or index.dtype is not torch.long
            or self.ndim != 1
            or not self.initialized
            or not isinstance(table, TensorDictBase)
            or table.device is None  # leaves on several devices
        ):
            return super().get(index)
        if index.device != table.device:
            index = index.to(table.device)
        if index.device.type == "cpu":
            if index.numel():
                low, high = torch.aminmax(index)
                if low < 0 or high >= len(self):
                    return super().get(index)
        elif storage_is_full(self):
            index = torch.where(index < 0, index + self.max_size, index)
        else:
            return super().get(index)
        batch = gather_rows(table, index)
        return super().get(index) if batch is None else batch
