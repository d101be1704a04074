"""The results layout: one folder per run (agent type, map), atomic writes, checkpoints.

    OUT/sweep.json                   the sweep's grid (a different grid in OUT is refused)
    OUT/results.csv                  one row per finished run (pandas.read_csv reads it)
    OUT/RUN/config.json              the run's full configuration
    OUT/RUN/log.txt                  progress lines
    OUT/RUN/call-0007.npz            records of jitted call 7 and the policy snapshot after it
    OUT/RUN/checkpoint.npz           the carry after the last finished call (replay: filled part
                                     only); removed once the run is finished
    OUT/RUN/diverged.json            which seed went non-finite in which call (a stopped run)
    OUT/RUN/summary.json             final evaluation; its presence marks the run finished

Every file is written to a temporary name and renamed, so a killed process leaves either
the old file or the new one, never half of one.
"""

from __future__ import annotations

import csv
import io
import json
import os
import re
import zipfile
from pathlib import Path

import jax
import numpy as np

from agents import replay


def run_slug(agent: str, map_name: str) -> str:
    """The folder name of the run of ``agent`` on ``map_name``."""
    clean = lambda text: re.sub(r"[^A-Za-z0-9.=-]+", "_", text).strip("_")
    return f"{clean(agent)}__{clean(map_name)}"


def atomic_write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    tmp.replace(path)


def atomic_write_json(path: Path, obj) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True, default=float) + "\n").encode())


def atomic_savez(path: Path, **arrays) -> None:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    atomic_write_bytes(path, buffer.getvalue())


class CorruptFileError(OSError):
    """A results file that cannot be read back (truncated, overwritten, not ours)."""


def _to_numpy(leaf):
    if isinstance(leaf, jax.Array) and jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
        return np.asarray(jax.random.key_data(leaf))
    return np.asarray(leaf)


def save_pytree(path: Path, tree, **extra) -> None:
    """The leaves of ``tree`` (PRNG keys as their raw data) plus ``extra`` arrays."""
    leaves = jax.tree.leaves(tree)
    atomic_savez(path, **{f"leaf{i:05d}": _to_numpy(x) for i, x in enumerate(leaves)}, **extra)


def load_pytree(path: Path, like, check_shapes: bool = True):
    """Leaves saved by ``save_pytree`` put back into the structure of ``like``; and the
    extra arrays. Raises ValueError when the file does not fit the structure."""
    try:
        with np.load(path) as data:
            stored = {k: data[k] for k in data.files}
    except (ValueError, EOFError, zipfile.BadZipFile) as err:
        raise CorruptFileError(f"{path} is corrupt ({err})") from None
    leaves, treedef = jax.tree.flatten(like)
    saved = [stored.pop(f"leaf{i:05d}", None) for i in range(len(leaves))]
    if any(s is None for s in saved) or any(k.startswith("leaf") for k in stored):
        raise ValueError(f"{path} does not match this run's state")
    restored = []
    for ref, value in zip(leaves, saved, strict=True):
        if isinstance(ref, jax.Array) and jax.dtypes.issubdtype(ref.dtype, jax.dtypes.prng_key):
            restored.append(jax.random.wrap_key_data(value, impl=jax.random.key_impl(ref)))
        else:
            if check_shapes and value.shape != np.shape(ref):
                raise ValueError(f"{path} does not match this run's state")
            restored.append(jax.numpy.asarray(value, dtype=ref.dtype))
    return jax.tree.unflatten(treedef, restored), stored


def save_checkpoint(path: Path, carry, **extra) -> None:
    """The carry with every replay buffer cut to its filled part (``agents.replay.pack``):
    a checkpoint grows with the transitions stored, not with the buffer's capacity."""
    save_pytree(path, replay.pack(carry), **extra)


def load_checkpoint(path: Path, like):
    """The carry of ``save_checkpoint``, buffers padded back to the shapes of ``like``."""
    packed, extra = load_pytree(path, replay.pack(like), check_shapes=False)
    carry = replay.unpack(packed, like)
    for got, ref in zip(jax.tree.leaves(carry), jax.tree.leaves(like), strict=True):
        if np.shape(got) != np.shape(ref):
            raise ValueError(f"{path} does not match this run's state")
    return carry, extra


def write_table(path: Path, rows: list[dict]) -> None:
    if not rows:
        return
    columns = sorted({k for row in rows for k in row}, key=lambda k: (k not in ("agent", "map"), k))
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=columns)
    writer.writeheader()
    for row in rows:
        writer.writerow(row)
    atomic_write_bytes(path, buffer.getvalue().encode())


def read_table(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))
