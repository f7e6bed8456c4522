"""Incremental replay-buffer checkpoints: each checkpoint writes only the rows stored since the
previous one, plus the sampler's and the writer's state.

``rb.dumps`` rewrites the whole preallocated storage (328 MB for 1e6 Fetch transitions) every
time. Here the stored rows go to immutable chunk files ``run_dir/buffer/rows-<first>-<stop>.pt``
(frames ``first … stop-1`` of the run, frame ``k`` in storage slot ``k % capacity``, as the
buffer's round-robin writer puts them), and each checkpoint's manifest lists the chunks that
rebuild its storage. Files are written to a temporary name and renamed; the caller renames
``checkpoint.pt`` last and then calls :func:`remove_unlisted`, so a kill at any point leaves
the previous checkpoint and every file it lists intact. The manifest keeps each file's size
and CRC-32, and a resume checks them before it reads the buffer.
"""

from __future__ import annotations

import os
import shutil
import uuid
import zlib
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.data import TensorDictReplayBuffer

FOLDER = "buffer"


def save_buffer(rb: TensorDictReplayBuffer, run_dir: Path, rows: int, previous: dict | None):
    """Writes frames ``previous["rows"] … rows-1`` of ``rb`` and its sampler and writer state
    under ``run_dir/buffer``; returns the manifest to keep in the checkpoint.

    Args:
        rows: frames written to ``rb`` since it was created, all through its round-robin
            writer (the recipe: every env step it collected).
        previous: the manifest of the previous checkpoint of this buffer (``None``: none).
    """
    folder = Path(run_dir) / FOLDER
    folder.mkdir(parents=True, exist_ok=True)
    capacity = rb.storage.max_size
    chunks = [] if previous is None else list(previous["chunks"])
    start = 0 if previous is None else previous["rows"]
    if rows < start:
        raise ValueError(f"rows={rows}: fewer than the {start} of the previous checkpoint.")
    if rows > start:
        first = max(start, rows - capacity)  # an older frame of the range is overwritten
        data = rb.storage.get(torch.arange(first, rows) % capacity)
        name = f"rows-{first:012d}-{rows:012d}.pt"
        _atomic_save(data.to_dict(), folder / name)
        chunks.append({"file": name, "first": first, "stop": rows, **fingerprint(folder / name)})
    chunks = [chunk for chunk in chunks if chunk["stop"] > rows - capacity]  # still in use
    state = f"state-{rows:012d}-{uuid.uuid4().hex[:8]}"
    rb.sampler.dumps(folder / f"{state}.tmp" / "sampler")
    rb.writer.dumps(folder / f"{state}.tmp" / "writer")
    os.replace(folder / f"{state}.tmp", folder / state)
    files = {
        str(path.relative_to(folder)): fingerprint(path)
        for path in sorted((folder / state).rglob("*"))
        if path.is_file()
    }
    return {"rows": rows, "chunks": chunks, "state": state, "files": files}


def fingerprint(path: Path) -> dict:
    """``{"bytes": size, "crc32": checksum}`` of a file (read in 1 MiB blocks)."""
    crc = 0
    with open(path, "rb") as f:
        while block := f.read(1 << 20):
            crc = zlib.crc32(block, crc)
    return {"bytes": path.stat().st_size, "crc32": crc}


def check_buffer_files(run_dir: Path, manifest: dict) -> None:
    """Raises ``ValueError`` naming the first file the manifest lists that is missing, or
    whose size or checksum differs from what the checkpoint recorded (manifests written
    before the fingerprints were kept are not checked)."""
    folder = Path(run_dir) / FOLDER
    listed = {chunk["file"]: chunk for chunk in manifest["chunks"]} | manifest.get("files", {})
    for name, recorded in listed.items():
        if "bytes" not in recorded:
            continue
        path = folder / name
        found = fingerprint(path) if path.is_file() else None
        if found != {"bytes": recorded["bytes"], "crc32": recorded["crc32"]}:
            what = (
                "is missing"
                if found is None
                else (f"has {found['bytes']} bytes (crc32 {found['crc32']:08x})")
            )
            raise ValueError(
                f"resume: the replay-buffer file {path} {what}; the checkpoint recorded "
                f"{recorded['bytes']} bytes (crc32 {recorded['crc32']:08x}). The run directory "
                "was changed or damaged after its checkpoint, so the buffer cannot be rebuilt: "
                "restore the directory from a copy, or start a new run."
            )


def load_buffer(rb: TensorDictReplayBuffer, run_dir: Path, manifest: dict) -> None:
    """Refills an empty ``rb`` from the chunks of ``manifest`` and restores its sampler and
    writer, as :func:`save_buffer` saved them."""
    check_buffer_files(run_dir, manifest)
    folder = Path(run_dir) / FOLDER
    capacity = rb.storage.max_size
    for chunk in manifest["chunks"]:  # in write order: a later chunk overwrites older slots
        rows = torch.load(folder / chunk["file"], weights_only=True)
        n = chunk["stop"] - chunk["first"]
        data = TensorDict(rows, batch_size=[n])
        rb.storage.set(torch.arange(chunk["first"], chunk["stop"]) % capacity, data)
    rb.sampler.loads(folder / manifest["state"] / "sampler")
    rb.writer.loads(folder / manifest["state"] / "writer")


def remove_unlisted(run_dir: Path, manifest: dict) -> None:
    """Deletes the chunk and state files of ``run_dir/buffer`` that ``manifest`` does not list
    (older checkpoints', or a killed save's)."""
    keep = {chunk["file"] for chunk in manifest["chunks"]} | {manifest["state"]}
    for path in (Path(run_dir) / FOLDER).iterdir():
        if path.name not in keep:
            shutil.rmtree(path) if path.is_dir() else path.unlink()


def _atomic_save(obj, path: Path) -> None:
    tmp = path.with_name(f"{path.name}.tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)
