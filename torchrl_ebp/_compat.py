"""Every private TorchRL / tensordict name the package touches, in one place, each with why.

Checked against torchrl 0.15.0 and tensordict 0.15.x; ``tests/test_compat.py`` fails, naming
the name, when an upgrade changes one. The samplers also subclass TorchRL's ``Sampler`` and
``PrioritizedSampler`` and so read and override their private members: those are listed in
:data:`SAMPLER_PRIVATES` and :data:`PRIORITIZED_PRIVATES` (checked by the same test).
"""

from __future__ import annotations

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase

# Called by ReplayBuffer._sample / TensorDictReplayBuffer._sample on the gathered batch, before
# the buffer's transform and in the sampling thread: the samplers write the HER relabel there.
RELABEL_HOOK = "_set_sample_names"

SAMPLER_PRIVATES = {
    "_rng": "the buffer's generator (rb.set_rng), which every draw uses",
    "_empty": "called by rb.empty(): the trajectory bookkeeping is dropped with the storage",
    RELABEL_HOOK: "overridden: writes the HER relabel into the gathered batch",
}
PRIORITIZED_PRIVATES = {
    "_sum_tree": "the priorities the PER draw scans (zeroed for slots that may not be drawn)",
    "_min_tree": "p_min of the importance weights",
    "_max_priority": "the priority a completed trajectory enters with",
    "_max_capacity": "checked against the storage: the C++ trees do not check bounds",
    "_maybe_init_from_storage": "sizes the trees from the storage at the first write; "
    "overridden: a move to the storage's device keeps the priorities",
    "_tree_device_from_storage": "the device the trees belong on (a CUDA storage's, else None)",
    "_device": "the trees' device, set when they move to the storage's",
    "_init": "makes new, empty trees in the sampler's dtype on its device",
    "_alpha": "the priority exponent",
    "_eps": "added to every |delta|",
    "_beta": "the importance-weight exponent (set through .beta)",
}


def leaf(table: TensorDictBase, key: NestedKey):
    """``table.get(key, None)`` for an unravelled key, without get()'s key parsing (the
    samplers read a few columns per write and per draw)."""
    return table._get_tuple(key, None) if type(key) is tuple else table._get_str(key, None)


def set_checked(batch: TensorDict, key: NestedKey, value: torch.Tensor) -> None:
    """``batch.set(key, value)`` skipping the shape and device checks the caller has made."""
    if isinstance(key, str):
        batch._set_str(key, value, inplace=False, validated=True)
    else:
        batch._set_tuple(key, value, inplace=False, validated=True)


def storage_table(storage):
    """The ``[N]`` tensordict a ``TensorStorage`` holds (``None`` before the first write)."""
    return getattr(storage, "_storage", None)


def storage_is_full(storage) -> bool:
    """Whether every slot of a ``TensorStorage`` has been written (no host sync)."""
    return storage._is_full


def plain_leaves(table: TensorDict):
    """``(key, value)`` of a ``TensorDict``'s own entries (tensors or sub-tensordicts), and
    whether it has dim names: the fast gather handles plain tables only."""
    return table._tensordict.items(), table._td_dim_names is not None


def new_tensordict(source: dict, batch_size, device) -> TensorDict:
    """A ``TensorDict`` of already-checked leaves, built without validation."""
    return TensorDict._new_unsafe(source, batch_size=batch_size, device=device)


def next_seed(seed: int) -> int:
    """The seed ``EnvBase.set_seed(seed)`` returns, which ``SerialEnv`` hands its next env
    (``torchrl._utils.seed_generator``)."""
    from torchrl._utils import seed_generator

    return seed_generator(seed)
