"""recipes/buffer_checkpoint.py: each checkpoint writes only the new rows, a buffer rebuilt from
the chunks equals the one saved (storage, sampler, writer: equal next batches), through ring
wraps, and a save killed before its checkpoint leaves the previous one whole."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import pytest
import torch
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_ebp import EnergyPrioritizedSampler, HindsightPERSampler, IndexSelectStorage

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))
import buffer_checkpoint as bc  # noqa: E402

T = 5  # every episode is 5 frames; trajectory ids count episodes


def buffer(capacity: int, sampler: str = "ebp", storage=IndexSelectStorage):
    her = dict(reward_fn=lambda ag, g: -(torch.linalg.norm(ag - g, dim=-1) > 0.05).float())
    if sampler == "per":
        made = HindsightPERSampler(**her, max_capacity=capacity, alpha=0.6, beta=0.4)
    else:
        made = EnergyPrioritizedSampler(**her)
    return TensorDictReplayBuffer(storage=storage(capacity), sampler=made, batch_size=8)


def episodes(make_frames, first: int, n: int):
    """``n`` episodes of ``T`` frames numbered from ``first``; energy 1 + id % 5."""
    return make_frames([[T] * n], first_id=first)


def fill(rb, make_frames, counts):
    written, episode = [], 0
    for n in counts:
        rb.extend(episodes(make_frames, episode, n))
        episode += n
        written.append(episode * T)
    return written


def assert_same_buffer(a, b, make_frames=None, next_id=None):
    """Equal storage and equal next batch; with ``make_frames``, also after both take the same
    next episodes (the writer's cursor and the sampler's records were restored too)."""
    for step in range(1 if make_frames is None else 2):
        if step:
            for rb in (a, b):
                rb.extend(episodes(make_frames, next_id, 1))
        assert len(a) == len(b)
        rows = torch.arange(len(a))
        assert (a.storage.get(rows) == b.storage.get(rows)).all()
        torch.manual_seed(7)
        first = a.sample()
        torch.manual_seed(7)
        second = b.sample()
        assert (first == second).all()


@pytest.mark.parametrize("sampler", ["ebp", "per"])
def test_each_save_writes_only_the_new_rows_and_loads_back(tmp_path, make_frames, sampler):
    rb = buffer(100, sampler)
    manifest = None
    written = fill(rb, make_frames, [2, 3])  # 10, then 25 frames
    if sampler == "per":  # priorities the learner fed back, not those the frames entered with
        rb.update_priority(torch.arange(25), torch.linspace(0.1, 5.0, 25))
    for rows in written:
        manifest = bc.save_buffer(rb, tmp_path, rows, manifest)
    assert [(c["first"], c["stop"]) for c in manifest["chunks"]] == [(0, 10), (10, 25)]
    second = torch.load(tmp_path / "buffer" / manifest["chunks"][1]["file"], weights_only=True)
    ids = second["collector"]["traj_ids"]
    assert ids.tolist() == [2] * 5 + [3] * 5 + [4] * 5  # episodes 2-4 only, in order
    fresh = buffer(100, sampler)
    bc.load_buffer(fresh, tmp_path, manifest)
    if sampler == "per":
        slots = torch.arange(100)
        expected = (torch.linspace(0.1, 5.0, 25) + rb.sampler._eps) ** 0.6
        torch.testing.assert_close(fresh.sampler._sum_tree[slots][:25], expected)
        assert fresh.sampler._sum_tree[slots].tolist() == rb.sampler._sum_tree[slots].tolist()
    assert_same_buffer(rb, fresh, make_frames, next_id=5)  # the writer's cursor came back too


def test_ring_wraps_keep_the_live_chunks_and_rebuild_the_same_buffer(tmp_path, make_frames):
    """Capacity 12, extends of 10 frames. Saved at 10 frames, then at 30 (two extends: only
    frames 18-29 are still stored, frame 0-9's chunk is wholly overwritten and dropped), then at
    40 (frames 28-39 stored: the 18-29 chunk is kept for its last two)."""
    rb = buffer(12)
    manifest, spans, episode = None, [], 0
    for extends in (1, 2, 1):
        for _ in range(extends):
            rb.extend(episodes(make_frames, episode, 2))
            episode += 2
        manifest = bc.save_buffer(rb, tmp_path, episode * T, manifest)
        spans.append([(c["first"], c["stop"]) for c in manifest["chunks"]])
        fresh, twin, other = buffer(12), buffer(12), buffer(12)
        for loaded in (fresh, twin, other):
            bc.load_buffer(loaded, tmp_path, manifest)
        assert_same_buffer(rb, fresh)
        assert_same_buffer(twin, other, make_frames, next_id=100)  # both write on from here
    assert spans == [[(0, 10)], [(18, 30)], [(18, 30), (30, 40)]]
    bc.remove_unlisted(tmp_path, manifest)
    files = sorted(p.name for p in (tmp_path / "buffer").iterdir())
    assert files == [c["file"] for c in manifest["chunks"]] + [manifest["state"]]
    # frame k is in slot k % 12: slot 0 holds frame 36 (episode 7), slot 5 frame 29 (episode 5)
    ids = fresh.storage.get(torch.tensor([0, 5]))["collector", "traj_ids"]
    assert ids.tolist() == [7, 5]


def test_a_save_killed_before_its_checkpoint_leaves_the_previous_one_whole(tmp_path, make_frames):
    rb = buffer(100)
    rows = fill(rb, make_frames, [2])
    kept = bc.save_buffer(rb, tmp_path, rows[-1], None)
    kept_copy = buffer(100)
    bc.load_buffer(kept_copy, tmp_path, kept)
    rb.extend(episodes(make_frames, 2, 2))
    bc.save_buffer(rb, tmp_path, 20, kept)  # ... and the process dies before checkpoint.pt
    bc.remove_unlisted(tmp_path, kept)  # the next save of the resumed run clears its files
    assert sorted(p.name for p in (tmp_path / "buffer").iterdir()) == sorted(
        [kept["chunks"][0]["file"], kept["state"]]
    )
    resumed = buffer(100)
    bc.load_buffer(resumed, tmp_path, kept)
    assert_same_buffer(kept_copy, resumed)
    assert len(resumed) == 10


def test_a_save_with_no_new_rows_and_a_save_after_a_resume(tmp_path, make_frames):
    """The end-of-epoch save and an interrupt save at the same point write no chunk twice; a
    buffer loaded from a manifest saves on from it (only its new rows)."""
    rb = buffer(100)
    first = bc.save_buffer(rb, tmp_path, fill(rb, make_frames, [2])[-1], None)
    again = bc.save_buffer(rb, tmp_path, 10, first)
    assert again["chunks"] == first["chunks"] and again["state"] != first["state"]
    bc.remove_unlisted(tmp_path, again)
    resumed = buffer(100)
    bc.load_buffer(resumed, tmp_path, again)
    resumed.extend(episodes(make_frames, 2, 1))
    later = bc.save_buffer(resumed, tmp_path, 15, again)
    assert [(c["first"], c["stop"]) for c in later["chunks"]] == [(0, 10), (10, 15)]
    rb.extend(episodes(make_frames, 2, 1))
    reloaded = buffer(100)
    bc.load_buffer(reloaded, tmp_path, later)
    assert_same_buffer(rb, reloaded)


def test_a_stock_storage_round_trips_too(tmp_path, make_frames):
    rb = buffer(40, storage=LazyTensorStorage)
    manifest = bc.save_buffer(rb, tmp_path, fill(rb, make_frames, [3])[-1], None)
    fresh = buffer(40, storage=LazyTensorStorage)
    bc.load_buffer(fresh, tmp_path, manifest)
    assert_same_buffer(rb, fresh)


def test_rows_behind_the_previous_checkpoint_are_refused(tmp_path, make_frames):
    rb = buffer(40)
    manifest = bc.save_buffer(rb, tmp_path, fill(rb, make_frames, [2])[-1], None)
    with pytest.raises(ValueError, match="rows=5: fewer than the 10"):
        bc.save_buffer(rb, tmp_path, 5, manifest)


@pytest.mark.parametrize("damage", ["truncated chunk", "flipped byte", "missing state file"])
def test_a_damaged_buffer_file_is_refused_naming_it(tmp_path, make_frames, damage):
    """A chunk cut to 0 bytes, one byte changed in the sampler's state, a deleted state file:
    the load refuses before it reads anything, naming the file and the recorded size."""
    rb = buffer(40, "per")
    manifest = bc.save_buffer(rb, tmp_path, fill(rb, make_frames, [2, 1])[-1], None)
    folder = tmp_path / "buffer"
    state_files = sorted(p for p in (folder / manifest["state"]).rglob("*") if p.is_file())
    assert {str(p.relative_to(folder)) for p in state_files} == set(manifest["files"])
    if damage == "truncated chunk":
        path = folder / manifest["chunks"][0]["file"]
        recorded = path.stat().st_size
        path.write_bytes(b"")
        expected = rf"{re.escape(str(path))} has 0 bytes .*recorded {recorded} bytes"
    elif damage == "flipped byte":
        path = max(state_files, key=lambda p: p.stat().st_size)
        data = bytearray(path.read_bytes())
        data[len(data) // 2] ^= 0x01
        path.write_bytes(bytes(data))
        name, size = re.escape(str(path)), len(data)
        expected = rf"{name} has {size} bytes \(crc32 [0-9a-f]{{8}}\).*recorded {size}"
    else:
        path = state_files[0]
        path.unlink()
        expected = rf"{re.escape(str(path))} is missing"
    fresh = buffer(40, "per")
    with pytest.raises(ValueError, match=expected):
        bc.load_buffer(fresh, tmp_path, manifest)
    assert len(fresh) == 0  # nothing was read
