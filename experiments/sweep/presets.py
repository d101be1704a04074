"""Presets: the schema every key and value is checked against, grid expansion (a list
value stands for its values), and the jobs of a grid: one per (agent type, map, noise)."""

from __future__ import annotations

import dataclasses
import difflib
import importlib.resources
import itertools
import json
import tomllib
from pathlib import Path

from agents.dqn import DQNConfig
from agents.ppo import PPOConfig
from dsmc.esr import Run, RunConfig, StageConfig
from experiments.sweep.errors import SweepError
from experiments.sweep.folder import run_slug
from racetrack_jax import TrackError, load_track, shipped_maps
from racetrack_jax.track import resolve_track_path

RUN_KEYS = {
    "episodes",
    "seeds",
    "first_seed",
    "snapshot_every",
    "snapshot_average",
    "random_start",
    "max_steps",
    "collision",
    "penalize_standing_still",
    "on_divergence",
}
STAGE_KEYS = {f.name for f in dataclasses.fields(StageConfig)}
DQN_KEYS = {f.name for f in dataclasses.fields(DQNConfig)} - {"replay"}
PPO_KEYS = {f.name for f in dataclasses.fields(PPOConfig)}


@dataclasses.dataclass(frozen=True)
class Job:
    agent: str
    map: str
    config: RunConfig

    @property
    def slug(self) -> str:
        return run_slug(self.agent, self.map, self.config.noise)


SOURCE = "_source"  # where load_preset read the preset: build_jobs' messages name it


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
    map_names = [entry["name"] for entry in preset["maps"]]
    for i, entry in enumerate(preset["agents"]):
        where = f"{source} [[agents]] #{i + 1} ({entry.get('name', '?')})"
        only = entry.get("maps", map_names)
        if not isinstance(only, list) or not only or not all(isinstance(m, str) for m in only):
            raise SweepError(f"{where}: maps must be a non-empty list of map names")
        if unknown := [m for m in only if m not in map_names]:
            raise SweepError(
                f"{where}: maps {unknown} are not in the preset's [[maps]] ({', '.join(map_names)})"
            )
        _check_table({k: v for k, v in entry.items() if k != "maps"}, AGENT_TYPES, where, grid=True)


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
    return {**preset, SOURCE: source}


def _expand(agent: dict, source: str) -> list[dict]:
    """An agent entry whose values are lists stands for their product (name: a template)."""
    layers = lambda k, v: AGENT_TYPES.get(k, "").startswith("tuple") and not isinstance(v[0], list)
    grid = {k: v for k, v in agent.items() if isinstance(v, list) and v and not layers(k, v) and k != "maps"}
    out = []
    for values in itertools.product(*grid.values()) if grid else [()]:
        entry = {**agent, **dict(zip(grid, values, strict=True))}
        try:
            entry["name"] = str(agent.get("name", "agent")).format(**entry)
        except (KeyError, IndexError, ValueError) as err:
            raise SweepError(
                f"{source}: agent name template {agent.get('name')!r}: no setting {err} to fill it"
            ) from None
        out.append(entry)
    return out


def parse_maps(
    items: list[str], known_noise: dict[str, float], where: str = "--maps"
) -> list[tuple[str, float]]:
    """Map entries NAME or NAME:NOISE (``--maps``, or a preset's [[maps]]: ``where``) as
    (name, noise), checked: a name, a noise in [0, 1], no entry twice."""
    out = []
    for item in items:
        name, _, noise = item.strip().partition(":")
        if not name:
            raise SweepError(f"{where} {item!r}: a map name is empty")
        try:
            value = float(noise) if noise else known_noise.get(name, 0.25)
        except ValueError:
            raise SweepError(f"{where} {item}: noise {noise!r} is not a number in [0, 1]") from None
        if not 0 <= value <= 1:
            raise SweepError(f"{where} {item}: noise {value} is not in [0, 1]")
        if (name, value) in out:
            raise SweepError(f"{where} names {name}:{value:g} twice")
        out.append((name, value))
    return out


def build_jobs(
    preset: dict, maps: list[str] | None = None, seeds: int | None = None, episodes: int | None = None
) -> list[Job]:
    """The grid's jobs: every agent type (expanded) on every map it names (default: all)."""
    source = preset.get(SOURCE, "the preset")
    known_noise = {m.get("name"): float(m.get("noise", 0.25)) for m in preset["maps"]}
    if maps is None:
        entries = [f"{m['name']}:{m.get('noise', 0.25)}" for m in preset["maps"]]
        map_list = parse_maps(entries, known_noise, f"{source} [[maps]]")
    else:
        map_list = parse_maps(maps, known_noise)
    try:
        for name, _ in map_list:
            load_track(name)
        map_list = [(_stored_map(name), noise) for name, noise in map_list]
    except TrackError as err:
        raise SweepError(str(err)) from err
    base = {k: preset[k] for k in RUN_KEYS if k in preset}
    if seeds is not None:
        base["seeds"] = seeds
    if episodes is not None:
        base["episodes"] = episodes
    jobs, names = [], set()
    for raw in preset["agents"]:
        for agent in _expand(raw, source):
            unknown = set(agent) - {"name", "learner", "maps"} - STAGE_KEYS - DQN_KEYS - PPO_KEYS
            if unknown:
                raise SweepError(f"{source}: agent {agent['name']!r}: unknown settings {sorted(unknown)}")
            if agent["name"] in names:
                raise SweepError(f"{source}: two agents are named {agent['name']!r}")
            names.add(agent["name"])

            def pick(keys, section, agent=agent):
                chosen = {**preset.get(section, {}), **{k: v for k, v in agent.items() if k in keys}}
                return _tupled(chosen)

            try:
                stage = StageConfig(**pick(STAGE_KEYS, "stage"))
                dqn = DQNConfig(**pick(DQN_KEYS, "dqn"))
                ppo = PPOConfig(**pick(PPO_KEYS, "ppo"))
                only = agent.get("maps")
                if only is not None:  # the maps it names, as the map list holds them
                    only = [_stored_map(str(m)) for m in only]
                for map_name, noise in map_list:
                    if only is not None and map_name not in only:
                        continue
                    config = RunConfig(
                        map=map_name, noise=noise, learner=agent.get("learner", "dqn"), stage=stage, dqn=dqn,
                        ppo=ppo, **base,
                    )  # fmt: skip
                    jobs.append(Job(agent=agent["name"], map=map_name, config=config))
            except (TypeError, ValueError) as err:
                raise SweepError(f"{source}: agent {agent['name']!r}: {err}") from err
    folders: dict[str, tuple] = {}
    for job in jobs:  # one folder per job ("DQN a" and "DQN_a" would share one, as could maps)
        identity = (job.agent, job.map, job.config.noise)
        other = folders.setdefault(job.slug, identity)
        if other != identity:
            if other[0] != job.agent:
                what = f"agents {other[0]!r} and {job.agent!r}"
            elif other[1] != job.map:
                what = f"maps {other[1]!r} and {job.map!r} (agent {job.agent!r})"
            else:
                what = f"noises {other[2]!r} and {job.config.noise!r} (agent {job.agent!r} on {job.map!r})"
            raise SweepError(f"{what} map to the same folder {job.slug!r}: rename one")
    return jobs


def select_agents(jobs: list[Job], names: list[str]) -> list[Job]:
    """The jobs of the agent types ``names`` (``--agents``), in the preset's order; a name
    the grid does not hold is a SweepError listing the ones it does (the nearest first)."""
    known = list(dict.fromkeys(j.agent for j in jobs))
    wanted = [n.strip() for n in names]
    for name in wanted:
        if name not in known:
            near = difflib.get_close_matches(name, known, n=1)
            hint = f"did you mean {near[0]!r}? " if near else ""
            raise SweepError(
                f"--agents {name!r}: no such agent type in this grid; {hint}agent types: {', '.join(known)}"
            )
    return [j for j in jobs if j.agent in wanted]


def config_dict(config: RunConfig) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(config)))


def job_record(job: Job) -> dict:
    """What identifies a run: its agent, configuration and the content of its track."""
    return {"agent": job.agent, **config_dict(job.config), "track_sha1": load_track(job.config.map).digest}


def _stored_map(name: str) -> str:
    """How a job names its map: a shipped map by its name, a track file by its absolute
    path, so that the run's config.json reads the same from any working directory."""
    path = resolve_track_path(name)
    return name if path == shipped_maps().get(name) else str(path.resolve())


def _tupled(section: dict) -> dict:
    """A section's lists (TOML's and JSON's) as the tuples the configs hold (layer sizes)."""
    return {k: tuple(v) if isinstance(v, list) else v for k, v in section.items()}


def run_from_record(record: dict, where) -> tuple[Job, Run]:
    """The job a run folder's ``config.json`` describes (``job_from_record``) and its Run; a
    configuration this version's library refuses is a SweepError naming ``where``."""
    job = job_from_record(record)
    try:
        return job, Run(job.config)
    except ValueError as err:
        raise SweepError(f"{where}: {err}") from None


def job_from_record(record: dict) -> Job:
    """The job a run folder's ``config.json`` (``job_record``) describes, so that a tool can
    read a kept run without its preset."""
    run = {k: v for k, v in record.items() if k not in ("agent", "track_sha1", "stage", "dqn", "ppo")}
    try:
        config = RunConfig(
            **run, stage=StageConfig(**_tupled(record["stage"])), dqn=DQNConfig(**_tupled(record["dqn"])),
            ppo=PPOConfig(**_tupled(record["ppo"])),
        )  # fmt: skip
        return Job(agent=record["agent"], map=config.map, config=config)
    except (KeyError, TypeError, ValueError) as err:
        raise SweepError(f"the run's config.json is no configuration this version reads: {err}") from err


def run_identity(slug: str, job: Job) -> dict:
    """The head of a tool's record of one kept run: its folder's name, agent, map, noise,
    episodes and seeds, so that every tool names a run alike."""
    cfg = job.config
    seeds = list(range(cfg.first_seed, cfg.first_seed + cfg.seeds))
    return {
        "run": slug,
        "agent": job.agent,
        "map": cfg.map,
        "noise": cfg.noise,
        "episodes": cfg.episodes,
        "seeds": seeds,
    }
