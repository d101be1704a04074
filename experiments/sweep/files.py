"""The results layout's file formats, apart from its layout (``experiments.sweep.folder``):
atomic writes, checked reads, the results table, pytrees on the host (checkpoints), and
the comparison of stored configurations.

Every file is written to a temporary name and renamed, so a killed process leaves either
the old file or the new one, never half of one.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import os
from pathlib import Path

import jax
import numpy as np

from agents import replay
from dsmc.esr import RunConfig
from dsmc.esr.config import LEARNER_KINDS
from experiments.sweep.errors import SweepError


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` whole or not at all: into a temporary file of this
    process, then renamed over it. A write that fails (a full disk, no permission) leaves
    ``path`` as it was and no temporary file, and is a SweepError naming the file."""
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        tmp.replace(path)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise SweepError(f"cannot write {path}: {err.strerror or err}") from None


def atomic_write_json(path: Path, obj) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True, default=float) + "\n").encode())


def atomic_savez(path: Path, **arrays) -> None:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    atomic_write_bytes(path, buffer.getvalue())


def read_json(path: Path, fix: str) -> dict:
    """A JSON file of the results folder; a corrupt one is a SweepError naming it and ``fix``."""
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise SweepError(f"{path} is corrupt or unreadable ({err}); {fix}") from None


def read_npz(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as data:
        return {k: data[k] for k in data.files}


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


def write_records(path: Path, columns: list[str], records: list[list]) -> None:
    """A CSV of ``columns`` and one line per record, written atomically."""
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(columns)
    writer.writerows(records)
    atomic_write_bytes(path, buffer.getvalue().encode())


def read_table(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


# --- checkpoints: any pytree, PRNG keys as their data, replay buffers cut ---------------------
@dataclasses.dataclass(frozen=True)
class _Key:
    """A typed PRNG key array on the host: its implementation's name and raw data."""

    impl: str
    data: np.ndarray


def _is_key(x) -> bool:
    return isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def to_host(tree):
    """Any pytree as picklable numpy: keys as ``_Key``, replay buffers cut to their filled
    part (``agents.replay.pack``): a checkpoint grows with the transitions stored."""
    to_np = lambda x: (
        _Key(str(jax.random.key_impl(x)), np.asarray(jax.random.key_data(x))) if _is_key(x) else np.asarray(x)
    )
    return jax.tree.map(to_np, replay.pack(tree))


def from_host(tree, like):
    """``to_host``'s inverse: keys rewrapped, buffers padded back to the shapes of ``like``
    (any pytree of the same structure). Raises ValueError when ``tree`` does not fit it."""
    is_key = lambda x: isinstance(x, _Key)
    if jax.tree.structure(tree, is_leaf=is_key) != jax.tree.structure(replay.pack(like)):
        raise ValueError("the checkpoint does not match this run's state")
    back = lambda x: jax.random.wrap_key_data(x.data, impl=x.impl) if is_key(x) else x
    restored = replay.unpack(jax.tree.map(back, tree, is_leaf=is_key), like)
    for got, ref in zip(jax.tree.leaves(restored), jax.tree.leaves(like), strict=True):
        if np.shape(got) != np.shape(ref):
            raise ValueError("the checkpoint does not match this run's state")
    return jax.tree.map(lambda x, ref: x if _is_key(ref) else jax.numpy.asarray(x, ref.dtype), restored, like)


def _flat(record: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in record.items():
        if isinstance(value, dict):
            out |= _flat(value, f"{prefix}{key}.")
        else:
            out[f"{prefix}{key}"] = value
    return out


DEFAULTS = _flat(
    json.loads(json.dumps(dataclasses.asdict(RunConfig())))
)  # a key a stored run lacks had its default then


# where a run's seeds compute, not what: the same run to float rounding (tests/test_esr.py
# compares a sharded run with its unsharded twin), so a resumed run may change it
PLACEMENT = ("shard_seeds",)


def _read_by_the_run(flat: dict) -> dict:
    """The settings a run reads: not the other learner's section, and of a plain run's
    [stage] only ``prop`` (the final evaluation's metric)."""
    kind = LEARNER_KINDS.get(flat.get("learner", DEFAULTS["learner"]))
    other = [
        f"{k.section}." for k in LEARNER_KINDS.values() if kind is not None and k.section != kind.section
    ]
    plain = flat.get("stage.method", DEFAULTS["stage.method"]) == "none"
    skip = lambda key: (
        any(key.startswith(section) for section in other)
        or (plain and key.startswith("stage.") and key != "stage.prop")
        or key in PLACEMENT
    )
    return {k: v for k, v in flat.items() if not skip(k)}


def config_changes(stored: dict, wanted: dict, ignore: tuple[str, ...] = ()) -> list[str]:
    """The settings a run reads in which a stored run's record differs from the wanted
    one, as "key: old -> new"; a key the stored record lacks (written before the key
    existed) counts as its default."""
    old, new = _flat(stored), _flat(wanted)
    keys = set(old) | set(new)
    old = _read_by_the_run({k: old.get(k, DEFAULTS.get(k)) for k in keys})
    new = _read_by_the_run({k: new.get(k, DEFAULTS.get(k)) for k in keys})
    changes = []
    for key in sorted(set(old) | set(new)):
        if key not in ignore and old.get(key) != new.get(key):
            changes.append(f"{key}: {old.get(key)!r} -> {new.get(key)!r}")
    return changes
