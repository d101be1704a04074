"""The results layout, and the only code that knows its file names (their formats:
``experiments.sweep.files``):

    OUT/sweep.json                   the sweep's grid (``SweepFolder``)
    OUT/results.csv                  one row per finished run (pandas.read_csv reads it)
    OUT/results_seeds.csv            long format, one row per run, seed, episode and metric
                                     (each snapshot's initial GRP, each call's loss and max |Q|)
    OUT/.sweep.lock                  held by the sweep running on OUT (``experiments.sweep.lock``)
    OUT/RUN/config.json              the run's full configuration (``RunFolder``)
    OUT/RUN/log.txt                  progress lines
    OUT/RUN/call-0007.npz            records of planned call 7 and the policy snapshot after it
    OUT/RUN/checkpoint.bin           the run's state after the last finished call: a checksum, an .npz
                                     of plain arrays (replay: filled part only); removed when finished
    OUT/RUN/diverged.json            which seed went non-finite in which call (a stopped run)
    OUT/RUN/curves.npz, best.npz     the final evaluation's learning curves and heatmaps
    OUT/RUN/policy.npz               the best snapshot's greedy policy (``experiments.watch``)
    OUT/RUN/summary.json             the final evaluation; its presence marks the run finished

Every file a run writes carries the digest of its config.json's settings
(``files.config_digest``), and a file whose digest is not the folder's is refused when read.
"""

from __future__ import annotations

import hashlib
import re
import shutil
import zipfile
from pathlib import Path

import jax
import numpy as np

from dsmc.esr import CallResult, Checkpoint
from experiments.sweep.errors import SweepError
from experiments.sweep.files import (
    atomic_savez,
    atomic_write_bytes,
    atomic_write_json,
    config_changes,
    config_digest,
    decode_checkpoint,
    encode_checkpoint,
    read_json,
    read_npz,
    write_records,
    write_table,
)
from experiments.sweep.progress import LoggedTime, logged_time

DIGEST = "config_digest"  # the key of every run file's configuration digest (files.config_digest)
CHECKPOINT, OLD_CHECKPOINT = "checkpoint.bin", "checkpoint.pkl"  # .bin: a header, then an .npz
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


class RunFolder:
    """The files of one run (agent type, map, noise) under a results folder."""

    KEPT = (
        "config.json",
        "summary.json",
        "curves.npz",
        "best.npz",
        "policy.npz",
        "log.txt",
    )  # a finished run's small files
    RESULTS = tuple(
        n for n in KEPT if n not in ("config.json", "log.txt")
    )  # what the final evaluation writes

    def __init__(self, out: Path, slug: str):
        self.slug, self.path = slug, out / slug
        self.restart_hint = f"run again with --restart-run {slug} to discard this run's partial state"

    def file(self, name: str) -> Path:
        return self.path / name

    @property
    def log(self) -> Path:
        return self.file("log.txt")

    def logged_time(self) -> LoggedTime | None:
        """The seconds its log shows the run took (``progress.logged_time``)."""
        return logged_time(self.log.read_text(errors="replace")) if self.log.exists() else None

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

    def _digest(self) -> str | None:
        """The stored configuration's digest (``files.config_digest``), which every file the
        run writes carries; None without a config.json."""
        stored = self.stored_config()
        return None if stored is None else config_digest(stored)

    def _save(self, name: str, **arrays) -> None:
        digest = self._digest()
        atomic_savez(self.file(name), **arrays, **({} if digest is None else {DIGEST: np.str_(digest)}))

    def _checked(self, path: Path, carried) -> None:
        """Refuse a file whose configuration digest is not the folder's config.json's (a file
        of another run's configuration: copied in, or left from before a change). Files
        written before the digest existed carry none and are read as they are."""
        ours = self._digest()
        if carried is not None and ours is not None and str(carried) != ours:
            raise SweepError(
                f"{path} is of another configuration than {self.file('config.json')} (digest {carried}, the "
                f"config's {ours}); {self.restart_hint}, or copy the run's files together"
            )

    def _load(self, path: Path) -> dict[str, np.ndarray]:
        arrays = read_npz(path)
        self._checked(path, arrays.pop(DIGEST, None))
        return arrays

    @property
    def started(self) -> bool:
        return self.file("config.json").exists()

    def _partial_files(self) -> list[Path]:
        """The files of a run in progress: its calls, checkpoint and divergence mark."""
        return [*self.path.glob("call-*.npz"), *map(self.file, (CHECKPOINT, OLD_CHECKPOINT, "diverged.json"))]

    def holds_state(self) -> bool:
        """Whether the folder holds any of a run's files beyond its configuration and log."""
        results = [self.file(n) for n in self.RESULTS]
        return any(path.exists() for path in self._partial_files() + results)

    # --- calls ---------------------------------------------------------------------------
    def write_call(self, i: int, result: CallResult) -> None:
        arrays = {f"rec_{k}": np.asarray(v) for k, v in result.records.items()}
        arrays |= {f"stage_{k}": np.asarray(v) for k, v in result.selections.items()}
        arrays["useful_steps"] = np.int64(result.useful_steps)
        arrays["computed_steps"] = np.int64(result.computed_steps)
        arrays |= {f"param{j:03d}": p for j, p in enumerate(result.params)}
        self._save(self._call(i).name, **arrays)

    def read_call(self, i: int) -> CallResult:
        arrays = self._load(self._call(i))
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
        """The checkpoint, plain arrays behind a checksummed header (``files.encode_checkpoint``)."""
        atomic_write_bytes(self.file(CHECKPOINT), encode_checkpoint(ckpt, marked))

    def load_checkpoint(self, like_seeds) -> tuple[Checkpoint, dict[int, int]] | None:
        """The saved checkpoint, its seeds' loop state in the structure and shapes of
        ``like_seeds`` (a fresh run's, every seed), and the marked seeds; None when there is
        none. A corrupt or foreign file is a SweepError, and so is an older version's
        (``checkpoint.pkl``: pickles, before version 2)."""
        if self.file(OLD_CHECKPOINT).exists():
            raise SweepError(
                f"{self.file(OLD_CHECKPOINT)} is an older version's checkpoint (pickled), which this code "
                f"does not read; {self.restart_hint}"
            )
        path = self.file(CHECKPOINT)
        if not path.exists():
            return None
        try:
            return decode_checkpoint(path.read_bytes(), like_seeds)
        except ValueError as err:
            raise SweepError(f"{path} {err}; {self.restart_hint}") from None
        except (OSError, KeyError, EOFError, zipfile.BadZipFile) as err:
            raise SweepError(f"{path} is corrupt ({err}); {self.restart_hint}") from None

    # --- the run's end -------------------------------------------------------------------
    def mark_diverged(self, info: dict) -> None:
        atomic_write_json(self.file("diverged.json"), info)

    @property
    def diverged(self) -> bool:
        return self.file("diverged.json").exists()

    def discard(self, keep_config: bool = True) -> None:
        """Remove the partial state (call files, checkpoint, divergence mark); with
        ``keep_config=False`` the configuration and the final evaluation's files too (a fresh
        start: no policy of the old run is left beside the new one's configuration)."""
        stale = self._partial_files()
        if not keep_config:
            stale += [self.file(n) for n in ("config.json", *self.RESULTS)]
        for path in stale:
            path.unlink(missing_ok=True)

    def copy_results(self, to: RunFolder) -> None:
        """This run's small files (``KEPT``: no call files, no checkpoint) into ``to``."""
        to.path.mkdir(parents=True, exist_ok=True)
        for name in self.KEPT:
            if self.file(name).exists():
                shutil.copyfile(self.file(name), to.file(name))
            else:  # never one run's summary beside another's heatmaps
                to.file(name).unlink(missing_ok=True)

    def finish(self, summary: dict) -> None:
        digest = self._digest()
        atomic_write_json(
            self.file("summary.json"), {**summary, **({} if digest is None else {DIGEST: digest})}
        )
        self.file(CHECKPOINT).unlink(missing_ok=True)  # the summary and the calls hold everything kept

    def healthy_seeds(self, first_seed: int, seeds: int) -> list[int]:
        """The places in the batch (0 .. seeds - 1) of the seeds that did not diverge (the
        summary names diverged seeds by id, first_seed ..); every seed while unfinished."""
        diverged = set((self.summary() or {}).get("diverged_seeds", ()))
        return [s for s in range(seeds) if first_seed + s not in diverged]

    def summary(self) -> dict | None:
        """The finished run's summary, checked: a ``row`` and ``best_by_seed`` mapping; None
        while the run is unfinished."""
        path = self.file("summary.json")
        if not path.exists():
            return None
        fix = "remove that run's folder to run it again"
        summary = read_json(path, fix)
        shaped = isinstance(summary, dict) and isinstance(summary.get("row"), dict)
        if not (shaped and isinstance(summary.get("best_by_seed", {}), dict)):
            raise SweepError(f"{path} is no run summary (a row and best_by_seed by seed); {fix}")
        self._checked(path, summary.pop(DIGEST, None))
        return summary

    def write_curves(self, curves: dict) -> None:
        self._save("curves.npz", **{k: np.asarray(v) for k, v in curves.items() if len(v)})

    def read_curves(self) -> dict[str, np.ndarray] | None:
        path = self.file("curves.npz")
        return self._load(path) if path.exists() else None

    def write_best(self, **maps) -> None:
        self._save("best.npz", **maps)

    def read_best(self) -> dict[str, np.ndarray] | None:
        path = self.file("best.npz")
        return self._load(path) if path.exists() else None

    def write_policy(self, policy, seed: int, episode: int) -> None:
        """The best snapshot's greedy policy: its pytree's leaves in order, and which
        snapshot it is."""
        leaves = {f"leaf_{i:03d}": np.asarray(x) for i, x in enumerate(jax.tree.leaves(policy))}
        self._save("policy.npz", seed=np.int64(seed), episode=np.int64(episode), **leaves)

    def read_policy(self, template) -> tuple[object, dict[str, int]]:
        """The kept policy in the structure of ``template`` (any pytree of the same
        structure, shapes and dtypes: ``jax.eval_shape`` of the run's learner's policy), and
        its ``seed`` and ``episode``; a SweepError where it is missing or does not fit."""
        path = self.file("policy.npz")
        if not path.exists():
            raise SweepError(
                f"{path} does not exist: the run is unfinished, or finished before runs kept their best "
                "policy; its call files hold every snapshot (RunFolder.read_call)"
            )
        try:
            data = self._load(path)
            snapshot = {"seed": int(data.pop("seed")), "episode": int(data.pop("episode"))}
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as err:
            raise SweepError(f"{path} is corrupt ({err})") from None
        like = jax.tree.leaves(template)
        leaves = [data[k] for k in sorted(data)]
        fits = len(leaves) == len(like) and all(
            x.shape == tuple(y.shape) and x.dtype == y.dtype for x, y in zip(leaves, like, strict=False)
        )
        if not fits:
            raise SweepError(
                f"{path} does not fit this run's network (its config.json): not this run's policy"
            )
        return jax.tree.unflatten(
            jax.tree.structure(template), [jax.numpy.asarray(x) for x in leaves]
        ), snapshot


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

    # the long table's metrics: (metric, its episodes' curve, its per-seed values' curve)
    SEED_METRICS = (
        ("initial_grp", "snapshot_episode", "snapshot_initial_grp"),
        ("loss", "call_episode", "loss"),
        ("q_abs_max", "call_episode", "q_abs_max"),
    )

    def write_seed_table(self, order: list[str]) -> None:
        """``results_seeds.csv``: every finished run's per-seed curves in long format (run,
        agent, map, noise, seed, episode, metric, value), for pandas; the seeds'
        values of ``results.csv``'s summaries, which ``curves.npz`` holds as arrays."""
        finished = set(self.finished())
        records = []
        for slug in [s for s in order if s in finished] + sorted(finished - set(order)):
            run = self.run(slug)
            row, curves = run.summary()["row"], run.read_curves() or {}
            first_seed = (run.stored_config() or {}).get("first_seed", 0)  # columns are seeds 0.. of the run
            for metric, episodes, values in self.SEED_METRICS:
                if episodes not in curves or values not in curves:
                    continue
                for i, episode in enumerate(curves[episodes]):
                    for seed, value in enumerate(curves[values][i], start=first_seed):
                        key = [slug, row["agent"], row["map"], row["noise"], seed, int(episode)]
                        records.append([*key, metric, f"{float(value):.7g}"])
        columns = ["run", "agent", "map", "noise", "seed", "episode", "metric", "value"]
        write_records(self.path / "results_seeds.csv", columns, records)
