"""The results layout, and the only code that knows its file names and formats:

    OUT/sweep.json                   the sweep's grid (``SweepFolder``)
    OUT/results.csv                  one row per finished run (pandas.read_csv reads it)
    OUT/.sweep.lock                  held by the sweep running on OUT
    OUT/RUN/config.json              the run's full configuration (``RunFolder``)
    OUT/RUN/log.txt                  progress lines
    OUT/RUN/call-0007.npz            records of planned call 7 and the policy snapshot after it
    OUT/RUN/checkpoint.pkl           the run's state after the last finished call (replay: filled
                                     part only); removed once the run is finished
    OUT/RUN/diverged.json            which seed went non-finite in which call (a stopped run)
    OUT/RUN/curves.npz, best.npz     the final evaluation's learning curves and heatmaps
    OUT/RUN/summary.json             the final evaluation; its presence marks the run finished

Every file is written to a temporary name and renamed, so a killed process leaves either
the old file or the new one, never half of one.
"""

from __future__ import annotations

import csv
import dataclasses
import fcntl
import hashlib
import io
import json
import os
import pickle
import re
import shutil
import zipfile
from pathlib import Path

import jax
import numpy as np

from agents import replay
from dsmc.esr import CallResult, Checkpoint, RunConfig
from experiments.sweep.errors import SweepError

CHECKPOINT_MAGIC = b"dsmc-esr checkpoint\n"
CHECKPOINT_VERSION = 1
MAX_PART = 96  # characters of a folder name's agent or map part (file names stop at 255 bytes)


def run_slug(agent: str, map_name: str, noise: float) -> str:
    """The folder name of the run of ``agent`` on ``map_name`` at ``noise``: characters
    other than letters, digits and ``.=-`` become ``_``. A track file's part is its stem and
    a short hash of its path (two files of one stem stay apart), a noise that ``%g`` does
    not hold exactly is written in full, and a part longer than ``MAX_PART`` is cut and
    hashed (file names stop at 255 bytes). Names that clean alike ("x y", "x_y") still
    meet: ``presets.build_jobs`` refuses a grid with two jobs in one folder."""
    clean = lambda text: re.sub(r"[^A-Za-z0-9.=-]+", "_", text).strip("_")
    digest = lambda text: hashlib.sha1(text.encode()).hexdigest()[:8]

    def bounded(text: str, cleaned: str) -> str:
        return cleaned if len(cleaned) <= MAX_PART else f"{cleaned[:MAX_PART]}-{digest(text)}"

    if map_name.endswith(".track"):
        track = f"{bounded(map_name, clean(Path(map_name).stem))}-{digest(map_name)}"
    else:
        track = bounded(map_name, clean(map_name))
    noise_text = f"{noise:g}" if float(f"{noise:g}") == noise else repr(float(noise))
    return f"{bounded(agent, clean(agent))}__{track}__{noise_text}"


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


def _read_by_the_run(flat: dict) -> dict:
    """The settings a run reads: not the other learner's section, and of a plain run's
    [stage] only ``prop`` (the final evaluation's metric)."""
    ppo = flat.get("learner", DEFAULTS["learner"]) == "ppo"
    plain = flat.get("stage.method", DEFAULTS["stage.method"]) == "none"
    skip = lambda key: (
        key.startswith("dqn." if ppo else "ppo.")
        or (plain and key.startswith("stage.") and key != "stage.prop")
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


class RunFolder:
    """The files of one run (agent type, map, noise) under a results folder."""

    KEPT = (
        "config.json",
        "summary.json",
        "curves.npz",
        "best.npz",
        "log.txt",
    )  # a finished run's small files

    def __init__(self, out: Path, slug: str):
        self.slug, self.path = slug, out / slug
        self.restart_hint = f"run again with --restart-run {slug} to discard this run's partial state"

    def file(self, name: str) -> Path:
        return self.path / name

    @property
    def log(self) -> Path:
        return self.file("log.txt")

    def _call(self, i: int) -> Path:
        return self.file(f"call-{i:04d}.npz")

    # --- configuration -------------------------------------------------------------------
    def stored_config(self) -> dict | None:
        path = self.file("config.json")
        return read_json(path, self.restart_hint) if path.exists() else None

    def write_config(self, record: dict) -> None:
        atomic_write_json(self.file("config.json"), record)

    def compatible(self, wanted: dict) -> list[str]:
        """How the stored configuration differs from ``wanted`` (``config_changes``, the
        track's content left out); [] when there is none or it is the same."""
        stored = self.stored_config()
        return [] if stored is None else config_changes(stored, wanted, ignore=("track_sha1",))

    @property
    def started(self) -> bool:
        return self.file("config.json").exists()

    # --- calls ---------------------------------------------------------------------------
    def write_call(self, i: int, result: CallResult) -> None:
        arrays = {f"rec_{k}": np.asarray(v) for k, v in result.records.items()}
        arrays |= {f"stage_{k}": np.asarray(v) for k, v in result.selections.items()}
        arrays["useful_steps"] = np.int64(result.useful_steps)
        arrays["computed_steps"] = np.int64(result.computed_steps)
        arrays |= {f"param{j:03d}": p for j, p in enumerate(result.params)}
        atomic_savez(self._call(i), **arrays)

    def read_call(self, i: int) -> CallResult:
        arrays = read_npz(self._call(i))
        pick = lambda prefix: {k[len(prefix) :]: v for k, v in arrays.items() if k.startswith(prefix)}
        params = [arrays[k] for k in sorted(k for k in arrays if k.startswith("param"))]
        return CallResult(
            records=pick("rec_"),
            selections=pick("stage_"),
            params=params,
            useful_steps=int(arrays["useful_steps"]),
            computed_steps=int(arrays["computed_steps"]),
        )

    @property
    def n_calls(self) -> int:
        """Call files the folder holds."""
        return len(list(self.path.glob("call-*.npz")))

    def read_calls(self) -> list[CallResult]:
        """Every call file, in plan order."""
        return [self.read_call(i) for i in range(self.n_calls)]

    def check_calls(self, n: int) -> None:
        """Calls 0 .. n-1 are there and readable (found now, not after training)."""
        for i in range(n):
            try:
                with np.load(self._call(i)) as data:
                    data.files  # noqa: B018 (reads the archive's directory)
            except FileNotFoundError:
                raise SweepError(f"{self._call(i)} is missing; {self.restart_hint}") from None
            except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:
                raise SweepError(f"{self._call(i)} is corrupt ({err}); {self.restart_hint}") from None

    # --- checkpoints ---------------------------------------------------------------------
    def save_checkpoint(self, ckpt: Checkpoint, marked: dict[int, int]) -> None:
        """The checkpoint behind a header: the format's name and version, and the SHA-256
        of the payload, so that a file changed on disk is refused, not resumed."""
        payload = pickle.dumps((to_host(ckpt), dict(marked)), protocol=5)
        header = CHECKPOINT_MAGIC + f"{CHECKPOINT_VERSION} {hashlib.sha256(payload).hexdigest()}\n".encode()
        atomic_write_bytes(self.file("checkpoint.pkl"), header + payload)

    def load_checkpoint(self, like_seeds) -> tuple[Checkpoint, dict[int, int]] | None:
        """The saved checkpoint, its seeds' loop state in the structure and shapes of
        ``like_seeds`` (a fresh run's, every seed), and the marked seeds; None when there is
        none. A corrupt or foreign file is a SweepError."""
        path = self.file("checkpoint.pkl")
        if not path.exists():
            return None
        data = path.read_bytes()
        if not data.startswith(CHECKPOINT_MAGIC):
            raise SweepError(
                f"{path} is no checkpoint of this version's format (an older version's, or not one); "
                f"{self.restart_hint}"
            )
        head, _, payload = data[len(CHECKPOINT_MAGIC) :].partition(b"\n")
        version, _, digest = head.decode(errors="replace").partition(" ")
        if version != str(CHECKPOINT_VERSION):
            raise SweepError(
                f"{path} is a version {version} checkpoint, this code reads {CHECKPOINT_VERSION}; {self.restart_hint}"
            )
        if hashlib.sha256(payload).hexdigest() != digest:
            raise SweepError(f"{path} is corrupt (its checksum does not match); {self.restart_hint}")
        try:
            ckpt, marked = pickle.loads(payload)
            if not isinstance(ckpt, Checkpoint):
                raise ValueError("not a run checkpoint")
        except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, ImportError) as err:
            raise SweepError(f"{path} is corrupt ({err}); {self.restart_hint}") from None
        try:
            seeds = from_host(ckpt.seeds, like_seeds)
        except ValueError as err:
            raise SweepError(f"{path}: {err}; {self.restart_hint}") from None
        return ckpt.replace(seeds=seeds), marked

    # --- the run's end -------------------------------------------------------------------
    def mark_diverged(self, info: dict) -> None:
        atomic_write_json(self.file("diverged.json"), info)

    @property
    def diverged(self) -> bool:
        return self.file("diverged.json").exists()

    def discard(self, keep_config: bool = True) -> None:
        """Remove the partial state (call files, checkpoint, divergence mark); with
        ``keep_config=False`` the configuration and any summary too (a fresh start)."""
        stale = [*self.path.glob("call-*.npz"), self.file("checkpoint.pkl"), self.file("diverged.json")]
        if not keep_config:
            stale += [self.file(n) for n in ("config.json", "summary.json", "curves.npz", "best.npz")]
        for path in stale:
            path.unlink(missing_ok=True)

    def copy_results(self, to: RunFolder) -> None:
        """This run's small files (``KEPT``: no call files, no checkpoint) into ``to``."""
        to.path.mkdir(parents=True, exist_ok=True)
        for name in self.KEPT:
            if self.file(name).exists():
                shutil.copyfile(self.file(name), to.file(name))

    def finish(self, summary: dict) -> None:
        atomic_write_json(self.file("summary.json"), summary)
        self.file("checkpoint.pkl").unlink(missing_ok=True)  # the summary and the calls hold everything kept

    def summary(self) -> dict | None:
        path = self.file("summary.json")
        return read_json(path, "remove that run's folder to run it again") if path.exists() else None

    def write_curves(self, curves: dict) -> None:
        atomic_savez(self.file("curves.npz"), **{k: np.asarray(v) for k, v in curves.items() if len(v)})

    def read_curves(self) -> dict[str, np.ndarray] | None:
        path = self.file("curves.npz")
        return read_npz(path) if path.exists() else None

    def write_best(self, **maps) -> None:
        atomic_savez(self.file("best.npz"), **maps)

    def read_best(self) -> dict[str, np.ndarray] | None:
        path = self.file("best.npz")
        return read_npz(path) if path.exists() else None


class SweepFolder:
    """A results folder: its grid (sweep.json), its table (results.csv), its runs."""

    def __init__(self, out: Path):
        self.path = out

    def run(self, slug: str) -> RunFolder:
        return RunFolder(self.path, slug)

    @property
    def table(self) -> Path:
        return self.path / "results.csv"

    def read_grid(self) -> dict | None:
        path = self.path / "sweep.json"
        return read_json(path, "remove it: each run's folder keeps its own state") if path.exists() else None

    def write_grid(self, grid: dict) -> None:
        atomic_write_json(self.path / "sweep.json", grid)

    def finished(self) -> list[str]:
        """The runs in the folder that have a summary, by folder name."""
        return sorted(p.parent.name for p in self.path.glob("*/summary.json"))

    def rows(self, order: list[str]) -> list[dict]:
        """One row per finished run in the folder, whatever command ran it; runs of
        ``order`` (the folder's grid) first, in that order."""
        finished = set(self.finished())
        slugs = [s for s in order if s in finished] + sorted(finished - set(order))
        return [self.run(s).summary()["row"] for s in slugs]

    def write_table(self, rows: list[dict]) -> None:
        write_table(self.table, rows)


class FolderLock:
    """An exclusive lock on a results folder: a second sweep on it fails at once instead of
    racing on sweep.json and repeating work."""

    def __init__(self, out: Path):
        self.path = out / ".sweep.lock"

    def __enter__(self):
        self.file = open(self.path, "a+")
        try:
            fcntl.flock(self.file, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self.file.seek(0)
            holder = self.file.read().strip() or "another process"
            self.file.close()
            raise SweepError(
                f"another sweep ({holder}) is running on {self.path.parent}; wait for it or use another --out"
            ) from None
        self.file.seek(0)
        self.file.truncate()
        self.file.write(f"pid {os.getpid()}")
        self.file.flush()
        return self

    def __exit__(self, *exc):
        fcntl.flock(self.file, fcntl.LOCK_UN)
        self.file.close()
