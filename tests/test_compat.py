"""The private TorchRL / tensordict behaviour the package relies on (torchrl_ebp/_compat.py and
the recipes), checked so that an upgrade that changes one fails here, naming it."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import ReplayBuffer
from torchrl.data.replay_buffers.samplers import PrioritizedSampler, RandomSampler

from torchrl_ebp import _compat


@pytest.mark.parametrize("buffer", [ReplayBuffer, TensorDictReplayBuffer])
def test_buffers_call_the_relabel_hook_on_the_gathered_batch_before_the_transform(buffer):
    """The hook sees the gathered batch (the sampler's index) and its output is what the
    buffer's transform reads and the caller gets."""
    seen = {}

    class Hooked(RandomSampler):
        def _set_sample_names(self, data):
            seen["rows"] = data["x"].clone()
            data["x"] = data["x"] * 10
            return data

    def transform(data):
        seen["transformed"] = data["x"].clone()
        return data

    rb = buffer(storage=LazyTensorStorage(8), sampler=Hooked(), transform=transform)
    rb.extend(TensorDict({"x": torch.arange(8.0)}, [8]))
    out = rb.sample(4)
    assert torch.equal(seen["transformed"], seen["rows"] * 10)
    assert torch.equal(out["x"], seen["rows"] * 10)
    assert _compat.RELABEL_HOOK == Hooked._set_sample_names.__name__


@pytest.mark.parametrize(
    "cls, names",
    [(RandomSampler, _compat.SAMPLER_PRIVATES), (PrioritizedSampler, _compat.PRIORITIZED_PRIVATES)],
)
def test_sampler_privates_exist(cls, names):
    sampler = cls(max_capacity=16, alpha=0.6, beta=0.4) if cls is PrioritizedSampler else cls()
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(16), sampler=sampler)
    rb.extend(TensorDict({"x": torch.arange(8.0)}, [8]))
    for name in names:
        assert hasattr(sampler, name) or hasattr(cls, name), f"{cls.__name__}.{name} is gone"
    if cls is PrioritizedSampler:
        # the trees hold (p + eps)^alpha per slot; _max_priority is (raw max, its slot)
        rb.update_priority(torch.tensor([3]), torch.tensor([4.0]))
        assert sampler._sum_tree[3] == pytest.approx((4.0 + sampler._eps) ** sampler._alpha)
        assert sampler._min_tree.query(0, 8) <= sampler._sum_tree[3]
        assert float(sampler._max_priority[0]) == pytest.approx(4.0)


def test_tensordict_privates_behave_as_the_package_uses_them():
    td = TensorDict({"a": torch.zeros(3), ("n", "b"): torch.ones(3, 2)}, [3])
    assert _compat.leaf(td, "a") is td["a"] and _compat.leaf(td, ("n", "b")) is td["n", "b"]
    assert _compat.leaf(td, "missing") is None and _compat.leaf(td, ("n", "missing")) is None
    _compat.set_checked(td, "c", torch.full((3,), 2.0))
    _compat.set_checked(td, ("n", "d"), torch.full((3,), 3.0))
    assert td["c"].tolist() == [2.0] * 3 and td["n", "d"].tolist() == [3.0] * 3
    leaves, named = _compat.plain_leaves(td)
    assert set(dict(leaves)) == {"a", "n", "c"} and named is False
    assert _compat.plain_leaves(td.refine_names("rows"))[1] is True
    made = _compat.new_tensordict({"a": torch.zeros(2)}, torch.Size([2]), None)
    assert type(made) is TensorDict and made.batch_size == (2,)


def test_storage_privates_behave_as_the_package_uses_them():
    storage = LazyTensorStorage(4)
    assert _compat.storage_table(storage) is None or not storage.initialized
    storage.set(torch.arange(3), TensorDict({"x": torch.arange(3.0)}, [3]))
    table = _compat.storage_table(storage)
    assert table.batch_size == (4,) and table["x"][:3].tolist() == [0.0, 1.0, 2.0]
    assert _compat.storage_is_full(storage) is False
    storage.set(torch.tensor([3]), TensorDict({"x": torch.tensor([3.0])}, [1]))
    assert _compat.storage_is_full(storage) is True


def test_the_recipes_private_uses_exist():
    """recipes/: the loss internals HERDDPGLoss, HERSACLoss and HERTD3Loss override or read,
    the MLP flag the twin critics refuse, the Ray constant the loopback start patches."""
    from torchrl.modules import MLP
    from torchrl.objectives import DDPGLoss, SACLoss, TD3Loss

    shared = ("_reduce_loss", "_forward_value_estimator_keys", "_maybe_get_priority_weight")
    privates = {
        DDPGLoss: (*shared, "_cached_detached_value_params"),
        SACLoss: (*shared, "_alpha", "_alpha_loss", "_cached_detached_qvalue_params"),
        TD3Loss: ("_cached_detach_qvalue_network_params",),
    }
    for loss, names in privates.items():
        for name in names:
            assert hasattr(loss, name), f"{loss.__name__}.{name} is gone"
    assert MLP(in_features=3, out_features=1, num_cells=[4])._reshape_out is False
    assert MLP(in_features=3, out_features=(2, 2), num_cells=[4])._reshape_out is True
    ray = pytest.importorskip("ray")
    from ray._private import ray_constants

    assert hasattr(ray_constants, "ENABLE_RAY_CLUSTER"), ray.__version__


def test_the_dispatch_mode_of_the_counters_exists():
    """benchmarks/algo_speed.py (matmul FLOPs) and tests/test_algos.py (matmul dtypes) count
    ops with torch's private ``TorchDispatchMode``."""
    from torch.utils import _python_dispatch

    assert hasattr(_python_dispatch, "TorchDispatchMode"), "torch moved TorchDispatchMode"


def test_next_seed_is_the_seed_set_seed_returns():
    """``_compat.next_seed`` is what ``EnvBase.set_seed`` returns and ``SerialEnv`` chains: a
    SerialEnv of 3 returns three steps of it."""
    from torchrl.envs import SerialEnv
    from torchrl.envs.libs.gym import GymEnv

    env = GymEnv("Pendulum-v1")
    assert env.set_seed(1234) == _compat.next_seed(1234) != 1234
    serial = SerialEnv(3, lambda: GymEnv("Pendulum-v1"))
    expected = _compat.next_seed(_compat.next_seed(_compat.next_seed(99)))
    assert serial.set_seed(99) == expected
    serial.close()
