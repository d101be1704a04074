"""The results layout's file formats, apart from its layout (``experiments.sweep.folder``):
atomic writes, checked reads, the results table, pytrees on the host (checkpoints), and
the comparison of stored configurations.

Every file is written to a temporary name and renamed, so a killed process leaves either
the old file or the new one, never half of one.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import io
import json
import os
from pathlib import Path

import jax
import numpy as np

from agents import replay
from dsmc.esr import Checkpoint, RunConfig
from dsmc.esr.config import LEARNER_KINDS
from dsmc.esr.driver import SeedCall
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


def check_json_target(path: Path | None) -> None:
    """A command's ``--json`` file, checked before any work: one that names a folder is a
    SweepError (None: no file asked for)."""
    if path is not None and path.is_dir():
        raise SweepError(f"--json {path} is a folder: name a file")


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


# --- checkpoints: arrays only, in the structure of the run that reads them ------------------
# A checkpoint holds no pickled objects: its pytrees are stored as their leaves in order and
# read back into the structure of the run that resumes (``like``), so a renamed class or
# module leaves a saved run readable, and loading one runs no code.
def _is_key(x) -> bool:
    return isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def _leaves_to_host(tree, prefix: str) -> dict[str, np.ndarray]:
    """``tree``'s leaves as numpy arrays named ``prefix/NNNNN`` (PRNG keys as their data),
    replay buffers cut to their filled part (``agents.replay.pack``): a checkpoint grows
    with the transitions stored."""
    leaves = jax.tree.leaves(replay.pack(tree))
    as_np = lambda x: np.asarray(jax.random.key_data(x)) if _is_key(x) else np.asarray(x)
    return {f"{prefix}/{i:05d}": as_np(x) for i, x in enumerate(leaves)}


def _leaves_from_host(arrays: dict, prefix: str, like):
    """``_leaves_to_host``'s inverse in the structure, dtypes and key types of ``like``,
    buffers padded back to its shapes. Raises ValueError when the arrays do not fit it."""
    ref_leaves, structure = jax.tree.flatten(replay.pack(like))
    names = sorted(k for k in arrays if k.startswith(prefix + "/"))
    if len(names) != len(ref_leaves):
        raise ValueError("does not match this run's state")
    back = [
        jax.random.wrap_key_data(arrays[n], impl=jax.random.key_impl(ref)) if _is_key(ref) else arrays[n]
        for n, ref in zip(names, ref_leaves, strict=True)
    ]
    restored = replay.unpack(jax.tree.unflatten(structure, back), like)
    for got, ref in zip(jax.tree.leaves(restored), jax.tree.leaves(like), strict=True):
        if np.shape(got) != np.shape(ref):
            raise ValueError("does not match this run's state")
    return jax.tree.map(lambda x, ref: x if _is_key(ref) else jax.numpy.asarray(x, ref.dtype), restored, like)


CHECKPOINT_MAGIC = b"dsmc-esr checkpoint\n"
CHECKPOINT_VERSION = 2  # 1: a pickle (checkpoint.pkl)


def encode_checkpoint(ckpt: Checkpoint, marked: dict[int, int]) -> bytes:
    """A run's checkpoint and marked seeds as one ``.npz`` of plain arrays behind a header:
    the format's name and version, and the payload's SHA-256, so that a file changed on
    disk is refused, not resumed."""
    arrays = _leaves_to_host(ckpt.seeds, "seeds")
    arrays |= {"seed_ids": ckpt.seed_ids, "position": ckpt.position, "work": ckpt.work}
    arrays |= {"marked": np.array(sorted(marked.items()), np.int64).reshape(-1, 2)}
    for j, (call, seed, result) in enumerate(ckpt.pending):
        head = f"pending/{j:05d}"
        arrays[f"{head}/call_seed"] = np.array([call, seed], np.int64)
        arrays[f"{head}/selection_episode"] = np.asarray(result.selection_episode)
        arrays |= {f"{head}/records/{k}": np.asarray(v) for k, v in result.records.items()}
        arrays |= {f"{head}/selections/{k}": np.asarray(v) for k, v in result.selections.items()}
        arrays |= {f"{head}/params/{i:05d}": np.asarray(v) for i, v in enumerate(result.params)}
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    payload = buffer.getvalue()
    header = f"{CHECKPOINT_VERSION} {hashlib.sha256(payload).hexdigest()}\n".encode()
    return CHECKPOINT_MAGIC + header + payload


def decode_checkpoint(data: bytes, like_seeds) -> tuple[Checkpoint, dict[int, int]]:
    """``encode_checkpoint``'s inverse, the seeds' loop state in the structure and shapes of
    ``like_seeds`` (a fresh run's, every seed). Raises ValueError, its message a predicate
    of the file ("is corrupt ..."), for another format or version, a changed payload or a
    state that does not fit (and zipfile's, numpy's errors for a payload that is no
    archive)."""
    if not data.startswith(CHECKPOINT_MAGIC):
        raise ValueError("is no checkpoint of this version's format")
    head, _, payload = data[len(CHECKPOINT_MAGIC) :].partition(b"\n")
    version, _, digest = head.decode(errors="replace").partition(" ")
    if version != str(CHECKPOINT_VERSION):
        raise ValueError(f"is a version {version} checkpoint, this code reads {CHECKPOINT_VERSION}")
    if hashlib.sha256(payload).hexdigest() != digest:
        raise ValueError("is corrupt (its checksum does not match)")
    with np.load(io.BytesIO(payload), allow_pickle=False) as archive:
        arrays = {k: archive[k] for k in archive.files}
    pending = []
    for head in sorted({"/".join(k.split("/")[:2]) for k in arrays if k.startswith("pending/")}):
        part = lambda kind, head=head: {
            k[len(f"{head}/{kind}/") :]: v for k, v in arrays.items() if k.startswith(f"{head}/{kind}/")
        }
        call, seed = (int(x) for x in arrays[f"{head}/call_seed"])
        params = [v for _, v in sorted(part("params").items())]
        result = SeedCall(part("records"), params, part("selections"), arrays[f"{head}/selection_episode"])
        pending.append((call, seed, result))
    ckpt = Checkpoint(
        seeds=_leaves_from_host(arrays, "seeds", like_seeds),
        seed_ids=arrays["seed_ids"],
        position=arrays["position"],
        pending=tuple(pending),
        work=arrays["work"],
    )
    return ckpt, {int(seed): int(call) for seed, call in arrays["marked"]}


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


def config_digest(record: dict) -> str:
    """A short hash of the settings a run reads (``config_changes``'s), the same for two
    records it finds no change between: keys at their default and the track's content are
    left out, so a key added later with its default leaves old runs' digests as they were."""
    flat = _flat(json.loads(json.dumps(record)))  # as config.json holds it: lists, not tuples
    full = _read_by_the_run({k: flat.get(k, DEFAULTS.get(k)) for k in set(flat) | set(DEFAULTS)})
    kept = {k: v for k, v in full.items() if k != "track_sha1" and (k not in DEFAULTS or v != DEFAULTS[k])}
    return hashlib.sha256(json.dumps(kept, sort_keys=True, default=str).encode()).hexdigest()[:16]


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
