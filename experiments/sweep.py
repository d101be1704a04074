"""Run a grid of agent types x maps x seeds (thesis chapter 6), resumably, then evaluate
every stored policy, keep the best per agent type and map, and write the report.

    python -m experiments.sweep --preset quick
    python -m experiments.sweep --preset thesis-g --dry-run

All seeds of one (agent type, map) train in one vmapped process; re-running the same
command skips finished runs and resumes unfinished ones from their last finished call.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import difflib
import fcntl
import importlib.resources
import itertools
import json
import multiprocessing
import os
import socket
import sys
import time
import tomllib
import zipfile
from pathlib import Path

import jax
import numpy as np

import dsmc
from agents.dqn import DQNConfig
from agents.ppo import PPOConfig
from dsmc.esr import Run, RunConfig, StageConfig, diverged, replay_memory
from experiments import results
from experiments.evaluate import final_evaluation
from experiments.report import ReportError, build_report
from racetrack_jax import Racetrack, TrackError, load_track

RUN_KEYS = {"episodes", "seeds", "snapshot_every", "random_start", "max_steps", "collision", "on_divergence"}
STAGE_KEYS = {f.name for f in dataclasses.fields(StageConfig)}
DQN_KEYS = {f.name for f in dataclasses.fields(DQNConfig)} - {"replay"}
PPO_KEYS = {f.name for f in dataclasses.fields(PPOConfig)}


class SweepError(ValueError):
    """Bad input: the message names the problem; the command exits with status 2."""


@dataclasses.dataclass(frozen=True)
class Job:
    agent: str
    map: str
    config: RunConfig

    @property
    def slug(self) -> str:
        return results.run_slug(self.agent, self.map)


# --- presets ------------------------------------------------------------------------------
def preset_names() -> list[str]:
    folder = importlib.resources.files("experiments") / "presets"
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def _field_types(cls) -> dict[str, str]:
    return {f.name: str(f.type) for f in dataclasses.fields(cls)}


RUN_TYPES = {k: v for k, v in _field_types(RunConfig).items() if k in RUN_KEYS}
SECTIONS = {
    "stage": _field_types(StageConfig),
    "dqn": _field_types(DQNConfig),
    "ppo": _field_types(PPOConfig),
}
AGENT_TYPES = {"name": "str", "learner": "str", **SECTIONS["ppo"], **SECTIONS["dqn"], **SECTIONS["stage"]}
AGENT_TYPES.pop("replay")  # implied by learner and method
SECTIONS["dqn"].pop("replay")
MAP_TYPES = {"name": "str", "noise": "float"}
TOP_TYPES = {"description": "str", **RUN_TYPES}


def _type_ok(value, annotation: str) -> bool:
    """Whether a TOML value fits a dataclass field's annotation (int, float, bool, str,
    tuple[int, ...], optionally | None)."""
    kinds = [a.strip() for a in annotation.split("|") if a.strip() != "None"]
    for kind in kinds:
        if kind == "bool" and isinstance(value, bool):
            return True
        if kind == "int" and isinstance(value, int) and not isinstance(value, bool):
            return True
        if kind == "float" and isinstance(value, int | float) and not isinstance(value, bool):
            return True
        if kind == "str" and isinstance(value, str):
            return True
        if (
            kind.startswith("tuple")
            and isinstance(value, list)
            and value
            and all(_type_ok(v, "int") for v in value)
        ):
            return True
    return False


def _check_table(table: dict, types: dict[str, str], where: str, grid: bool = False) -> None:
    """Every key known (with the nearest valid key named) and every value of its type; with
    ``grid``, a list value is a grid of values of the type."""
    for key, value in table.items():
        if key not in types:
            near = difflib.get_close_matches(key, types, n=1)
            hint = f"; did you mean {near[0]!r}?" if near else f"; valid keys: {', '.join(sorted(types))}"
            raise SweepError(f"{where}: unknown key {key!r}{hint}")
        kind = types[key]
        values = value if grid and isinstance(value, list) and not kind.startswith("tuple") else [value]
        if (
            grid
            and isinstance(value, list)
            and kind.startswith("tuple")
            and value
            and isinstance(value[0], list)
        ):
            values = value  # a grid of layer-size lists
        for v in values:
            if not _type_ok(v, kind):
                raise SweepError(f"{where}: {key} = {v!r} is not of type {kind.replace(' | None', '')}")


def validate_preset(preset: dict, source: str) -> None:
    """Check every table and key of a preset against the schema before anything runs."""
    known = {**TOP_TYPES, "maps": "list", "agents": "list", **dict.fromkeys(SECTIONS, "table")}
    _check_table(
        {k: v for k, v in preset.items() if k not in ("maps", "agents", *SECTIONS)}, known | TOP_TYPES, source
    )
    for section, types in SECTIONS.items():
        if section in preset:
            if not isinstance(preset[section], dict):
                raise SweepError(f"{source}: [{section}] must be a table")
            _check_table(preset[section], types, f"{source} [{section}]")
    for key in ("maps", "agents"):
        if (
            not isinstance(preset.get(key), list)
            or not preset[key]
            or not all(isinstance(e, dict) for e in preset[key])
        ):
            raise SweepError(f"{source}: needs a non-empty [[{key}]] list")
    for i, entry in enumerate(preset["maps"]):
        _check_table(entry, MAP_TYPES, f"{source} [[maps]] #{i + 1}")
        if "name" not in entry:
            raise SweepError(f"{source} [[maps]] #{i + 1}: needs a name")
    for i, entry in enumerate(preset["agents"]):
        _check_table(
            entry, AGENT_TYPES, f"{source} [[agents]] #{i + 1} ({entry.get('name', '?')})", grid=True
        )


def load_preset(name_or_path: str) -> dict:
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.parent != Path("."):
        if not path.is_file():
            raise SweepError(f"{path}: no such preset file")
        text, source = path.read_text(), str(path)
    else:
        if name_or_path not in preset_names():
            raise SweepError(f"unknown preset {name_or_path!r}; presets: {', '.join(preset_names())}")
        resource = importlib.resources.files("experiments") / "presets" / f"{name_or_path}.toml"
        text, source = resource.read_text(), f"preset {name_or_path}"
    try:
        preset = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise SweepError(f"{source}: malformed TOML: {err}") from err
    validate_preset(preset, source)
    return preset


def _expand(agent: dict) -> list[dict]:
    """An agent entry whose values are lists stands for their product (name: a template)."""
    layers = lambda k, v: AGENT_TYPES.get(k, "").startswith("tuple") and not isinstance(v[0], list)
    grid = {k: v for k, v in agent.items() if isinstance(v, list) and v and not layers(k, v)}
    out = []
    for values in itertools.product(*grid.values()) if grid else [()]:
        entry = {**agent, **dict(zip(grid, values, strict=True))}
        try:
            entry["name"] = str(agent.get("name", "agent")).format(**entry)
        except (KeyError, IndexError, ValueError) as err:
            raise SweepError(
                f"agent name template {agent.get('name')!r}: no setting {err} to fill it"
            ) from None
        out.append(entry)
    return out


def build_jobs(
    preset: dict, maps: list[str] | None = None, seeds: int | None = None, episodes: int | None = None
) -> list[Job]:
    known_noise = {m.get("name"): float(m.get("noise", 0.25)) for m in preset["maps"]}
    if maps is None:
        map_list = list(known_noise.items())
    else:
        map_list = []
        for item in maps:
            name, _, noise = item.partition(":")
            try:
                value = float(noise) if noise else known_noise.get(name, 0.25)
            except ValueError:
                raise SweepError(f"--maps {item}: noise {noise!r} is not a number in [0, 1]") from None
            map_list.append((name, value))
    for name, _ in map_list:
        try:
            load_track(name)
        except TrackError as err:
            raise SweepError(str(err)) from err
    base = {k: preset[k] for k in RUN_KEYS if k in preset}
    if seeds is not None:
        base["seeds"] = seeds
    if episodes is not None:
        base["episodes"] = episodes
    jobs, names = [], set()
    for raw in preset["agents"]:
        for agent in _expand(raw):
            unknown = set(agent) - {"name", "learner"} - STAGE_KEYS - DQN_KEYS - PPO_KEYS
            if unknown:
                raise SweepError(f"agent {agent['name']!r}: unknown settings {sorted(unknown)}")
            if agent["name"] in names:
                raise SweepError(f"two agents are named {agent['name']!r}")
            names.add(agent["name"])

            def pick(keys, section, agent=agent):
                chosen = {**preset.get(section, {}), **{k: v for k, v in agent.items() if k in keys}}
                return {k: tuple(v) if isinstance(v, list) else v for k, v in chosen.items()}  # layer sizes

            try:
                stage = StageConfig(**pick(STAGE_KEYS, "stage"))
                dqn = DQNConfig(**pick(DQN_KEYS, "dqn"))
                ppo = PPOConfig(**pick(PPO_KEYS, "ppo"))
                for map_name, noise in map_list:
                    config = RunConfig(
                        map=map_name, noise=noise, learner=agent.get("learner", "dqn"), stage=stage, dqn=dqn,
                        ppo=ppo, **base,
                    )  # fmt: skip
                    jobs.append(Job(agent=agent["name"], map=map_name, config=config))
            except (TypeError, ValueError) as err:
                raise SweepError(f"agent {agent['name']!r}: {err}") from err
    folders: dict[str, str] = {}
    for job in jobs:  # folder names must tell agents apart ("DQN a" and "DQN_a" would share one)
        other = folders.setdefault(job.slug, job.agent)
        if other != job.agent:
            raise SweepError(
                f"agents {other!r} and {job.agent!r} map to the same folder {job.slug!r}: rename one"
            )
    return jobs


def config_dict(config: RunConfig) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(config)))


def job_record(job: Job) -> dict:
    """What identifies a run: its agent, configuration and the content of its track."""
    return {"agent": job.agent, **config_dict(job.config), "track_sha1": load_track(job.config.map).digest}


# --- progress -------------------------------------------------------------------------------
class Progress:
    """A live line per run on a terminal; off a terminal (nohup, a pipe) one plain line per
    finished call and per phase; always the run's log."""

    def __init__(self, log: Path, label: str, total: int):
        self.log, self.label, self.total = log, label, total
        self.tty = sys.stderr.isatty()
        self.start = time.perf_counter()

    def log_line(self, line: str) -> None:
        """A phase or event: into the log, and onto the terminal on its own line."""
        with open(self.log, "a") as f:
            f.write(f"{time.strftime('%H:%M:%S')} {self.label}: {line}\n")
        clear = "\r\033[K" if self.tty else ""
        print(f"{clear}{self.label}: {line}", file=sys.stderr, flush=True)

    def update(self, done: int, first_done: int, note: str) -> None:
        elapsed = time.perf_counter() - self.start
        rate = (done - first_done) / elapsed if elapsed > 0 and done > first_done else 0.0
        eta = (self.total - done) / rate if rate else float("nan")
        line = f"{self.label}: {done}/{self.total} episodes {note} ETA {eta:.0f}s"
        with open(self.log, "a") as f:
            f.write(f"{time.strftime('%H:%M:%S')} {line}\n")
        if self.tty:
            print(f"\r\033[K{line}", end="" if done < self.total else "\n", file=sys.stderr, flush=True)
        else:
            print(f"{time.strftime('%H:%M:%S')} {line}", file=sys.stderr, flush=True)


# --- one run ---------------------------------------------------------------------------------
def read_json(path: Path, fix: str) -> dict:
    """A JSON file of the results folder; a corrupt one is a SweepError naming it and ``fix``."""
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise SweepError(f"{path} is corrupt or unreadable ({err}); {fix}") from None


def restart_hint(job: Job) -> str:
    return f"run again with --restart-run {job.slug} to discard this run's partial state"


def check_calls(folder: Path, done: int, job: Job) -> None:
    """Every call file a resumed run needs is there and readable (found now, not after training)."""
    for i in range(done):
        path = folder / f"call-{i:04d}.npz"
        try:
            with np.load(path) as data:
                data.files  # noqa: B018 (reads the archive's directory)
        except FileNotFoundError:
            raise SweepError(f"{path} is missing; {restart_hint(job)}") from None
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:
            raise SweepError(f"{path} is corrupt ({err}); {restart_hint(job)}") from None


def run_job(job: Job, out: Path, final_eval: str = "exact", label: str = "") -> dict:
    folder = out / job.slug
    summary_path = folder / "summary.json"
    if summary_path.exists():
        return read_json(summary_path, restart_hint(job))
    folder.mkdir(parents=True, exist_ok=True)
    config_path = folder / "config.json"
    wanted = job_record(job)
    divergence = folder / "diverged.json"
    stored = read_json(config_path, restart_hint(job)) if config_path.exists() else None
    if divergence.exists() and stored is not None and stored != wanted:
        # the diverged run is of no use: a changed configuration starts the run afresh
        for stale in [*folder.glob("call-*.npz"), folder / "checkpoint.npz", divergence]:
            stale.unlink(missing_ok=True)
    elif stored is not None and stored != wanted:
        if {**stored, "track_sha1": None} == {**wanted, "track_sha1": None}:
            raise SweepError(
                f"the track {job.config.map!r} changed since the run in {folder} started (content "
                f"{stored.get('track_sha1')} -> {wanted['track_sha1']}); restore it, or use another --out"
            )
        raise SweepError(f"{folder} holds a run of a different configuration")
    results.atomic_write_json(config_path, wanted)
    run = Run(job.config)
    plan = run.plan()
    state = run.init(jax.random.key(0))
    marked = {}
    checkpoint = folder / "checkpoint.npz"
    if checkpoint.exists():
        try:
            full, extra = results.load_checkpoint(checkpoint, run.final(state))
            state = run.resume(full, extra)
        except results.CorruptFileError as err:
            raise SweepError(f"{err}; {restart_hint(job)}") from None
        except (ValueError, KeyError) as err:  # the run code's own message: another run's state
            raise SweepError(f"{str(err).strip(chr(39))}; {restart_hint(job)}") from None
        marked = {int(s): int(c) for s, c in extra.get("marked", np.zeros((0, 2), np.int64))}
        check_calls(folder, state.emitted, job)
    done = state.emitted
    progress = Progress(folder / "log.txt", label or job.slug, job.config.episodes)
    first = plan[done - 1]["end"] if done else 0
    started = time.perf_counter()
    progress.log_line(f"training from episode {first}" if done else "training")
    for i, result in run.calls(state):
        records = result.records
        arrays = {f"rec_{k}": np.asarray(v) for k, v in records.items()}
        arrays |= {f"stage_{k}": np.asarray(v) for k, v in result.selections.items()}
        arrays["useful_steps"] = np.int64(result.useful_steps)
        arrays["computed_steps"] = np.int64(result.computed_steps)
        begin, end = plan[i]["start"], plan[i]["end"]
        for seed, what in diverged(records).items():
            where = f"seed {seed} diverged in call {i} (episodes {begin}-{end}): {what}"
            if job.config.on_divergence == "stop":
                results.atomic_write_json(
                    divergence, {"seed": seed, "call": i, "episodes": [begin, end], "what": what}
                )
                progress.log_line(f"stopped: {where}")
                raise SweepError(
                    f"run {job.slug}: {where}; calls 0-{i - 1} are kept in {folder}. Change the "
                    'configuration (a lower [dqn] lr, say) and run again, or set on_divergence = "mark"'
                )
            if seed not in marked:
                marked[seed] = i
                progress.log_line(f"marked: {where}")
        arrays |= {f"param{j:03d}": p for j, p in enumerate(result.params)}
        results.atomic_savez(folder / f"call-{i:04d}.npz", **arrays)
        full, extra = run.checkpoint(state)
        results.save_checkpoint(
            checkpoint,
            full,
            calls=np.int64(i + 1),
            marked=np.array(sorted(marked.items()), np.int64).reshape(-1, 2),
            **extra,
        )
        del full
        note = f"useful {result.useful_fraction:.2f}"
        if "rec_e_orig" in arrays and np.isfinite(arrays["rec_psi"][-1]).all():
            note += f" E(J_O) {arrays['rec_e_orig'][-1].mean():.3f} psi {arrays['rec_psi'][-1].mean():.2f}"
        frontier = arrays.get("stage_frontier_pseudo")  # [selections, S, 3]
        if frontier is not None and len(frontier) and np.isfinite(frontier[-1]).any():
            low, p10, median = np.nanmin(frontier[-1], 0)  # min / 10th pct / median
            note += f" pseudo frontier {low:.0f}/{p10:.0f}/{median:.0f}"
        note += f" loss {arrays['rec_loss'].mean():.3g} max|Q| {arrays['rec_q_abs_max'].max():.3g}"
        progress.update(end, first, note)
    carry = run.final(state)
    n_snapshots = sum(step["snapshot"] for step in plan)
    progress.log_line(
        f"final evaluation ({final_eval}) of {n_snapshots} snapshots x {job.config.seeds} seeds"
    )
    # the optimal values need the exact state space: skipped (NaN) where it cannot fit
    with_optimal = final_eval == "exact" or dsmc.state_space_bytes(run.env) < 0.4 * physical_memory()
    summary = final_evaluation(
        run, job, folder, plan, carry, engine=final_eval, diverged_seeds=sorted(marked),
        with_optimal=with_optimal, progress=progress.log_line,
    )  # fmt: skip
    row = summary["row"]
    progress.log_line(f"done: initial GRP {row['initial_grp']:.3f}, global GRP {row['global_grp']:.3f}")
    summary["train_seconds_this_process"] = time.perf_counter() - started
    summary["process"] = process_info()
    results.atomic_write_json(summary_path, summary)
    checkpoint.unlink(missing_ok=True)  # the summary and the call files hold everything kept
    return summary


def process_info() -> dict:
    """Where a run executed: its process, host and (in a Ray worker) Ray node."""
    info = {"pid": os.getpid(), "host": socket.gethostname()}
    ray = sys.modules.get("ray")
    if ray is not None and ray.is_initialized():
        context = ray.get_runtime_context()
        info |= {"ray_node": context.get_node_id(), "ray_worker": context.get_worker_id()}
    return info


def check_ray_address(address: str) -> None:
    """A HOST:PORT address must answer before Ray is asked (Ray itself retries for minutes)."""
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit():
        raise SweepError(f"--address {address!r}: expected HOST:PORT or 'auto'")
    try:
        socket.create_connection((host, int(port)), timeout=5).close()
    except OSError as err:
        raise SweepError(
            f"--address {address}: no Ray cluster answers there ({err.strerror or err})"
        ) from None


def run_on_ray(jobs: list[Job], out: Path, final_eval: str, address: str | None) -> list[dict]:
    """Each (agent type, map) run as a Ray task on the cluster at ``address`` ('auto': the
    one this machine belongs to); the same folders and skip / resume rules (``out`` must be
    a path every node sees). Results in job order."""
    try:
        import ray
    except ImportError as err:
        raise SweepError("--executor ray needs Ray: pip install '.[ray]'") from err
    address = address or "auto"
    if address != "auto":
        check_ray_address(address)
    try:
        ray.init(address=address, log_to_driver=False)
    except (ConnectionError, RuntimeError, ValueError) as err:
        raise SweepError(f"--address {address}: cannot connect to a Ray cluster ({err})") from None
    task = ray.remote(num_cpus=1)(run_job)
    try:
        refs = [task.remote(job, out.resolve(), final_eval, f"{job.agent} @ {job.map}") for job in jobs]
        return ray.get(refs)
    except ray.exceptions.RayTaskError as err:
        if isinstance(err.cause, SweepError):
            raise SweepError(str(err.cause)) from None
        raise
    finally:
        ray.shutdown()


def _die_with_parent(parent: int) -> None:
    """Pool worker start-up: the kernel kills this worker when the sweep's process dies
    (even by SIGKILL), so that no worker writes into a folder a resumed sweep has locked."""
    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    if os.getppid() != parent:  # the parent died before prctl took effect
        os._exit(1)


def default_jobs(n_runs: int) -> int:
    """Runs at once by default: one per CPU core on a CPU backend (a run keeps about one
    core busy: 2 runs on 2 cores measured 1.3x the throughput of one), at most the number of
    runs; 1 on an accelerator, whose memory one process takes."""
    if jax.default_backend() != "cpu":
        return 1
    return max(1, min(os.cpu_count() or 1, n_runs))


def run_local(jobs: list[Job], out: Path, final_eval: str, n_jobs: int) -> list[dict]:
    """The runs in this process (``n_jobs`` 1) or in a pool of ``n_jobs`` processes; results
    in job order either way."""
    labels = [f"[{k + 1}/{len(jobs)}] {job.agent} @ {job.map}" for k, job in enumerate(jobs)]
    n_jobs = min(n_jobs, len(jobs))
    if n_jobs <= 1:
        return [run_job(job, out, final_eval, label) for job, label in zip(jobs, labels, strict=True)]
    context = multiprocessing.get_context("spawn")  # JAX holds threads: no fork
    pool = concurrent.futures.ProcessPoolExecutor(
        max_workers=n_jobs, mp_context=context, initializer=_die_with_parent, initargs=(os.getpid(),)
    )
    futures = [
        pool.submit(run_job, job, out, final_eval, label) for job, label in zip(jobs, labels, strict=True)
    ]
    try:
        rows = [f.result() for f in futures]
    except BaseException:  # an error or Ctrl-C: stop the other runs now (they resume later)
        workers = list(getattr(pool, "_processes", {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for worker in workers:
            worker.terminate()
        raise
    pool.shutdown()
    return rows


def collect_rows(out: Path, order: list[str]) -> list[dict]:
    """The results table: one row per finished run in ``out``, whatever command ran it;
    runs of ``order`` (the folder's grid) first, in that order."""
    finished = {p.parent.name: p for p in out.glob("*/summary.json")}
    slugs = [s for s in order if s in finished] + sorted(set(finished) - set(order))
    return [read_json(finished[s], "remove that run's folder to run it again")["row"] for s in slugs]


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


# --- dry run ----------------------------------------------------------------------------------
def estimate(jobs: list[Job]) -> list[tuple[float, float]]:
    """(low, high) seconds per job, timed on this machine: a compiled probe of two blocks
    (with their stages) of each distinct (learner, method, engine, map, seeds) gives the
    seconds per environment step of all seeds; low assumes the whole run keeps the
    measured (early, short) episode length, high assumes every episode runs to max_steps."""
    measured = {}
    costs = []
    for job in jobs:
        cfg = job.config
        key = (cfg.learner, cfg.stage.method, cfg.stage.evaluation, cfg.map, cfg.seeds)
        if key not in measured:
            block = cfg.stage.interval
            stage = dataclasses.replace(cfg.stage, W=block, U=block)
            probe = Run(dataclasses.replace(cfg, episodes=2 * block, stage=stage, snapshot_every=block))
            for _ in range(2):  # the second pass runs compiled code
                state, started = probe.init(jax.random.key(0)), time.perf_counter()
                results_ = [result for _, result in probe.calls(state)]
                seconds = time.perf_counter() - started
            useful = sum(r.useful_steps for r in results_)
            computed = sum(r.computed_steps for r in results_)
            length = useful / (cfg.seeds * 2 * block)  # steps per episode
            measured[key] = (seconds / (computed / cfg.seeds), length)
        step_s, length = measured[key]
        costs.append((cfg.episodes * length * step_s, cfg.episodes * cfg.max_steps * step_s))
    return costs


def physical_memory() -> int:
    """Bytes of memory of this machine."""
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def space_memory(job: Job, final_eval: str) -> float:
    """Bytes of the exact state space a run builds: ESR's stages and pseudo tables live on
    it, and so does the exact final evaluation; 0 where the run needs none."""
    if not job.config.stage.staged and final_eval != "exact":
        return 0.0
    return float(dsmc.state_space_bytes(Racetrack(load_track(job.config.map))))


def check_memory(jobs: list[Job], replay: list[float], space: list[float]) -> None:
    """Refuse, before the first episode, a grid with a run that cannot fit this machine's
    memory: its replay buffers, at a checkpoint a host copy of their filled part (twice the
    replay), and the exact state space must fit in 80% of it. Runs run one at a time (per
    process), so the largest run counts."""
    limit = 0.8 * physical_memory()
    for job, need, states in zip(jobs, replay, space, strict=True):
        if 2 * need + states > limit:
            fix = "set a smaller [dqn] capacity (a FIFO ring) or fewer seeds"
            if states > limit / 2:
                fix = "this map's exact state space is too large for ESR or --final-eval exact; use --final-eval smc with a plain method"
            raise SweepError(
                f"run {job.slug} needs {need / 2**30:.1f} GiB of replay memory ({job.config.seeds} seeds; twice "
                f"that at a checkpoint) and {states / 2**30:.1f} GiB for the exact state space, more than this "
                f"machine's {limit / 2**30:.1f} GiB allow: {fix}"
            )


def print_estimate(
    jobs: list[Job], costs: list[tuple[float, float]], memory: list[float], space: list[float]
) -> None:
    head = f"{'agent':<44} {'map':<16} {'seeds':>5} {'episodes':>9} {'replay GiB':>10} {'states GiB':>10}"
    print(f"{head} {'hours (low-high)':>17}")
    for job, (low, high), need, states in zip(jobs, costs, memory, space, strict=True):
        hours = f"{low / 3600:.2f}-{high / 3600:.2f}"
        print(
            f"{job.agent:<44} {job.map:<16} {job.config.seeds:>5} {job.config.episodes:>9} "
            f"{need / 2**30:>10.2f} {states / 2**30:>10.2f} {hours:>17}"
        )
    low, high = (sum(c[i] for c in costs) / 3600 for i in (0, 1))
    print(f"{len(jobs)} runs, estimated {low:.1f} to {high:.1f} hours in total on this machine")
    print("(low: episodes as short as when training starts; high: every episode lasts max_steps)")
    largest = max(2 * m + x for m, x in zip(memory, space, strict=True))
    print(
        f"memory of the largest run: {largest / 2**30:.2f} GiB (machine: {physical_memory() / 2**30:.1f} GiB)"
    )


# --- the command -----------------------------------------------------------------------------
def parse_args(argv):
    parser = argparse.ArgumentParser(
        prog="python -m experiments.sweep",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--preset",
        default="quick",
        help=f"preset name ({', '.join(preset_names())}) or a .toml file (default quick)",
    )
    parser.add_argument(
        "--maps", help="comma-separated maps, each optionally NAME:NOISE (default: the preset's)"
    )
    parser.add_argument("--seeds", type=int, help="seeds per agent type and map (default: the preset's)")
    parser.add_argument("--episodes", type=int, help="training episodes per run (default: the preset's)")
    parser.add_argument("--out", type=Path, default=Path("runs"), help="results folder (default runs/)")
    parser.add_argument(
        "--dry-run", action="store_true", help="print the grid and a measured cost estimate, run nothing"
    )
    parser.add_argument(
        "--final-eval",
        choices=("exact", "smc"),
        default="exact",
        help="engine of the final evaluation (default exact)",
    )
    parser.add_argument("--no-report", action="store_true", help="skip building the report at the end")
    parser.add_argument(
        "--executor",
        choices=("local", "ray"),
        default="local",
        help="local: runs one after another in this process; ray: one Ray task per run (pip install .[ray])",
    )
    parser.add_argument(
        "--address", help="Ray cluster address (default: connect to a running cluster, 'auto')"
    )
    parser.add_argument(
        "--jobs",
        type=int,
        default=None,
        help="local: runs at once, each in its own process (default: one per CPU core, 1 on an accelerator)",
    )
    parser.add_argument(
        "--restart-run",
        action="append",
        metavar="RUN",
        help="discard the partial state of run folder RUN (repeatable) and run it afresh",
    )
    parser.add_argument(
        "--shard-seeds",
        action="store_true",
        help="lay each run's seed axis over all local JAX devices (when they divide the seeds)",
    )
    args = parser.parse_args(argv)
    if args.seeds is not None and args.seeds < 1:
        parser.error("--seeds must be at least 1")
    if args.episodes is not None and args.episodes < 1:
        parser.error("--episodes must be at least 1")
    if args.jobs is not None and args.jobs < 1:
        parser.error("--jobs must be at least 1")
    return args


def check_out(out: Path) -> None:
    """The results folder must be a folder this process can write."""
    if out.exists() and not out.is_dir():
        raise SweepError(f"--out {out} is a file, not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as err:
        raise SweepError(f"--out {out} cannot be written: {err.strerror}") from None


def main(argv=None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    try:
        preset = load_preset(args.preset)
        maps = args.maps.split(",") if args.maps else None
        jobs = build_jobs(preset, maps, args.seeds, args.episodes)
        if args.shard_seeds:
            jobs = [
                dataclasses.replace(j, config=dataclasses.replace(j.config, shard_seeds=True)) for j in jobs
            ]
        grid = {
            "preset": args.preset,
            "jobs": {j.slug: job_record(j) for j in jobs},
        }
        memory = [replay_memory(j.config) for j in jobs]
        space = [space_memory(j, args.final_eval) for j in jobs]
        check_memory(jobs, memory, space)
        if args.dry_run:
            print_estimate(jobs, estimate(jobs), memory, space)
            return 0
        check_out(args.out)
        with FolderLock(args.out):
            rows = run_grid(args, jobs, grid)
    except SweepError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("\nstopped: run the same command again to resume from the last finished call", file=sys.stderr)
        return 130
    if not args.no_report:
        try:
            path = build_report(args.out)
        except ReportError as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        print(f"report: {path}")
    print(f"results: {args.out / 'results.csv'} ({len(rows)} runs)")
    return 0


def run_grid(args, jobs: list[Job], grid: dict) -> list[dict]:
    """Record the grid in sweep.json, run what is not finished, and write the table of every
    finished run in the folder (the caller holds the folder's lock)."""
    sweep_file = args.out / "sweep.json"
    for slug in args.restart_run or ():
        if slug not in grid["jobs"]:
            raise SweepError(f"--restart-run {slug}: no such run in this grid ({', '.join(grid['jobs'])})")
        folder = args.out / slug
        for stale in [
            *folder.glob("call-*.npz"),
            *(folder / n for n in ("checkpoint.npz", "config.json", "diverged.json", "summary.json")),
        ]:
            stale.unlink(missing_ok=True)
    if sweep_file.exists():
        stored = read_json(sweep_file, "remove it: each run's folder keeps its own state")
        for slug, job in grid["jobs"].items():
            # a run never started, or stopped by divergence, takes the new config
            folder = args.out / slug
            replaceable = (folder / "diverged.json").exists() or not (folder / "config.json").exists()
            # a changed track is named by run_job, with both contents
            same = lambda a, b: {**a, "track_sha1": None} == {**b, "track_sha1": None}
            if slug in stored.get("jobs", {}) and not same(stored["jobs"][slug], job) and not replaceable:
                raise SweepError(
                    f"{args.out} holds results of a different config for {slug}; use another --out"
                )
        grid["jobs"] = {**stored.get("jobs", {}), **grid["jobs"]}
    results.atomic_write_json(sweep_file, grid)
    order = list(grid["jobs"])
    try:
        if args.executor == "ray":
            run_on_ray(jobs, args.out, args.final_eval, args.address)
        else:
            run_local(jobs, args.out, args.final_eval, args.jobs or default_jobs(len(jobs)))
    finally:  # the finished runs are in the table even when a later one fails
        rows = collect_rows(args.out, order)
        if rows:
            results.write_table(args.out / "results.csv", rows)
    return rows


if __name__ == "__main__":
    raise SystemExit(main())
