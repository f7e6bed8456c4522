"""IndexSelectStorage reads exactly what LazyTensorStorage reads, by a faster gather."""

from __future__ import annotations

import pytest
import torch
from tensordict import NonTensorData, TensorDict
from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer

from torchrl_ebp import EnergyPrioritizedSampler, IndexSelectStorage
from torchrl_ebp.storage import gather_rows


def _frames(n: int, first: int = 0) -> TensorDict:
    ids = torch.arange(first, first + n)
    return TensorDict(
        {
            "observation": ids.float().unsqueeze(-1).expand(n, 5).clone(),
            "flag": ids % 2 == 0,
            ("collector", "traj_ids"): ids,
            ("next", "observation"): ids.float().unsqueeze(-1).expand(n, 5) + 1,
            ("next", "deep", "value"): ids.double().reshape(n, 1, 1),
        },
        [n],
    )


def _pair(capacity: int, *writes: TensorDict):
    stock, fast = LazyTensorStorage(capacity), IndexSelectStorage(capacity)
    for storage in (stock, fast):
        rb = TensorDictReplayBuffer(storage=storage)
        for data in writes:
            rb.extend(data)
    return stock, fast


@pytest.mark.parametrize("full", [False, True])
def test_reads_equal_the_stock_storage(full):
    writes = (_frames(30), _frames(30, 30)) if full else (_frames(12),)
    stock, fast = _pair(40, *writes)
    n = len(stock)
    for index in (
        torch.randint(n, (64,)),  # what samplers return
        torch.arange(n),
        torch.tensor([0, n - 1, 0]),
        torch.zeros(0, dtype=torch.long),
        torch.tensor([-1, -n, 3]),  # negative: the stock wrap
        3,
        slice(2, 9),
        torch.tensor([2, 5], dtype=torch.int32),
    ):
        expected, got = stock.get(index), fast.get(index)
        assert got.batch_size == expected.batch_size
        assert (got == expected).all(), index
        assert set(got.keys(True, True)) == set(expected.keys(True, True))
        for key in expected.keys(True, True):
            assert got[key].dtype == expected[key].dtype and got[key].shape == expected[key].shape
    # a copy: writing into a read batch leaves the storage alone
    before = fast.get(torch.tensor([0]))["observation"].clone()
    batch = fast.get(torch.tensor([0, 1]))
    batch["observation"].fill_(-5)
    assert torch.equal(fast.get(torch.tensor([0]))["observation"], before)


def test_out_of_range_raises_like_the_stock_storage():
    stock, fast = _pair(40, _frames(12))
    for index in (torch.tensor([0, 12]), torch.tensor([-13]), torch.tensor([39])):
        with pytest.raises(IndexError):
            stock.get(index)
        with pytest.raises(IndexError):
            fast.get(index)


def test_non_tensor_leaves_fall_back_to_the_stock_read():
    data = _frames(6)
    table = data.clone()
    table["note"] = NonTensorData("episode", batch_size=[6])
    assert gather_rows(table, torch.tensor([1, 2])) is None
    assert gather_rows(data, torch.tensor([1, 2]))["observation"][:, 0].tolist() == [1.0, 2.0]


def test_in_a_replay_buffer_with_the_samplers(make_frames, reward_fn, tmp_path):
    frames = make_frames([[5, 7, 4, 6, 3, 5]])
    batches = []
    for storage in (LazyTensorStorage, IndexSelectStorage):
        rb = TensorDictReplayBuffer(
            storage=storage(64), sampler=EnergyPrioritizedSampler(reward_fn), batch_size=32
        )
        rb.extend(frames)
        torch.manual_seed(0)
        batches.append(rb.sample())
    assert (batches[0] == batches[1]).all()
    # checkpoints are the stock storage's
    rb.dumps(tmp_path)
    other = TensorDictReplayBuffer(
        storage=IndexSelectStorage(64), sampler=EnergyPrioritizedSampler(reward_fn), batch_size=32
    )
    other.loads(tmp_path)
    torch.manual_seed(1)
    a = rb.sample()
    torch.manual_seed(1)
    assert (other.sample() == a).all()
    plain = TensorDictReplayBuffer(storage=IndexSelectStorage(8), sampler=RandomSampler())
    plain.extend(frames[:8])
    drawn = plain.sample(64)  # the rows at the drawn slots, every field from the same row
    assert torch.equal(drawn["step"], frames["step"][drawn["index"]])
    assert torch.equal(drawn["achieved_goal"], frames["achieved_goal"][drawn["index"]])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU")
def test_cuda_reads_equal_the_stock_storage():
    stock, fast = LazyTensorStorage(40, device="cuda"), IndexSelectStorage(40, device="cuda")
    for storage in (stock, fast):
        rb = TensorDictReplayBuffer(storage=storage)
        rb.extend(_frames(30))
        rb.extend(_frames(30, 30))  # full: the fast read
    index = torch.tensor([0, 39, -1, 7], device="cuda")
    assert (fast.get(index) == stock.get(index)).all()
    partial = IndexSelectStorage(40, device="cuda")
    TensorDictReplayBuffer(storage=partial).extend(_frames(12))
    assert (
        partial.get(torch.tensor([1, 11], device="cuda"))["flag"].cpu()
        == torch.tensor([False, False])
    ).all()
