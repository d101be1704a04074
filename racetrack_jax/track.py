"""Racetrack maps: parsing, map lookup and the per-cell observation features.

The format and the features are racetrackgym 0.3.0's (``racetrackgym/parser.py`` and
``Map.init_distances``): a ``dim: H W`` header, then H rows of W cells, ``.`` free,
``s`` start, ``g`` goal, ``x`` wall. racetrackgym also ships maps with ``i`` cells, which
its simulator treats as ordinary free (drivable, non-terminal) cells; so do we.
Coordinates are (row, col), as in racetrackgym.
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import importlib.metadata
from functools import cached_property
from pathlib import Path

import numpy as np

FREE, START, GOAL, WALL = 0, 1, 2, 3
_CELL_CODES = {".": FREE, "i": FREE, "s": START, "g": GOAL, "x": WALL}
_CODE_BYTES = str.maketrans({char: chr(code) for char, code in _CELL_CODES.items()})  # a row at C speed

# Wall-distance directions, racetrackgym's order (Map.calculate_wall_distances).
WALL_DIRECTIONS = np.array(
    [(-1, -1), (0, -1), (1, -1), (-1, 0), (1, 0), (-1, 1), (0, 1), (1, 1)], dtype=np.int32
)
N_FEATURES = 11


class TrackError(ValueError):
    """A track file or name that cannot be used; the message names the file, line and column."""


@dataclasses.dataclass(frozen=True, eq=False)
class Track:
    """A parsed map. Static: hashable by content, so it can key jit caches.

    Attributes:
        name: map name (file stem) for display and records.
        grid: int8[H, W] cell codes FREE / START / GOAL / WALL.
        features: int32[H, W, 11] racetrackgym's features per cell (8 wall distances,
            then dx, dy, |dx| + |dy| to the nearest goal cell); zero on goal and wall cells.
    """

    name: str
    grid: np.ndarray
    features: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return self.grid.shape

    @cached_property
    def digest(self) -> str:
        """SHA-1 of the cell grid: identifies the map's content."""
        return hashlib.sha1(self.grid.tobytes() + str(self.grid.shape).encode()).hexdigest()

    def __hash__(self) -> int:
        return hash(self.digest)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Track) and self.digest == other.digest

    def cells(self, *codes: int) -> np.ndarray:
        """int32[N, 2] (row, col) of cells with one of ``codes``, in row-major order."""
        return np.argwhere(np.isin(self.grid, codes)).astype(np.int32)

    @cached_property
    def start_cells(self) -> np.ndarray:
        return self.cells(START)

    @cached_property
    def goal_cells(self) -> np.ndarray:
        return self.cells(GOAL)

    @cached_property
    def free_cells(self) -> np.ndarray:
        """Non-terminal cells (free and start): racetrackgym's random-start cells."""
        return self.cells(FREE, START)

    def cell_index(self, pos):
        """Row-major cell index ``row * W + col`` of (row, col) positions [..., 2] (NumPy or
        JAX): the one flat cell numbering of heatmaps, counts and per-cell tables."""
        return pos[..., 0] * self.grid.shape[1] + pos[..., 1]

    @cached_property
    def goal_distance(self) -> np.ndarray:
        """int32[H, W]: path length in cells (4-neighbour steps over non-wall cells) from
        each cell to the nearest goal cell, by breadth-first search; -1 where no path or on
        walls. ESR's frontier measure: how close pseudo initial states come to the goal."""
        height, width = self.grid.shape
        dist = np.full((height, width), -1, np.int32)
        frontier = [tuple(c) for c in self.goal_cells.tolist()]
        for r, c in frontier:
            dist[r, c] = 0
        while frontier:
            nxt = []
            for r, c in frontier:
                for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                    rr, cc = r + dr, c + dc
                    if (
                        0 <= rr < height
                        and 0 <= cc < width
                        and dist[rr, cc] < 0
                        and self.grid[rr, cc] != WALL
                    ):
                        dist[rr, cc] = dist[r, c] + 1
                        nxt.append((rr, cc))
            frontier = nxt
        return dist

    @cached_property
    def max_speed(self) -> tuple[int, int]:
        """Largest |velocity| per axis of any non-terminal state reachable from rest.

        After its velocity on an axis last was 0, a car at speed k on that axis has moved
        at least 1 + 2 + ... + k = k(k+1)/2 cells along it, and it still stands on the map,
        so k(k+1)/2 <= extent - 1.
        """
        return tuple(_largest_triangular_root(extent - 1) for extent in self.grid.shape)


def _largest_triangular_root(room: int) -> int:
    k = 0
    while (k + 1) * (k + 2) // 2 <= room:
        k += 1
    return k


def map_directory() -> Path:
    """The ``maps`` folder inside the installed racetrackgym distribution (not imported)."""
    try:
        dist = importlib.metadata.distribution("racetrackgym")
    except importlib.metadata.PackageNotFoundError as err:
        raise TrackError("racetrackgym is not installed; it ships the named maps") from err
    for file in dist.files or ():
        parts = Path(str(file)).parts
        if len(parts) >= 2 and parts[:2] == ("racetrackgym", "maps"):
            return Path(str(dist.locate_file(Path("racetrackgym") / "maps")))
    raise TrackError("the installed racetrackgym distribution has no maps folder")


def shipped_maps() -> dict[str, Path]:
    """Every ``.track`` file shipped with racetrackgym, by name (templates excluded)."""
    root = map_directory()
    maps = {}
    for path in sorted(root.rglob("*.track")):
        if "templates" not in path.relative_to(root).parts:
            maps.setdefault(path.stem, path)
    return maps


def resolve_track_path(name_or_path: str | Path) -> Path:
    """A path to an existing file, or a racetrackgym map name (``maze``, ``river-deadend``...)."""
    path = Path(name_or_path)
    if not str(name_or_path).strip():
        raise TrackError("a map name is empty")
    maps = shipped_maps()
    # a file wins only where the name is a path or a file: a folder named like a map does not hide it
    if path.suffix == ".track" or path.is_file() or len(path.parts) > 1 or path.name not in maps:
        if path.is_file():
            return path
        if path.suffix == ".track" or len(path.parts) > 1:
            raise TrackError(f"{path}: no such track file")
        near = difflib.get_close_matches(path.name, maps, n=3)
        hint = f"did you mean {', '.join(map(repr, near))}? " if near else ""
        raise TrackError(f"unknown map {path.name!r}; {hint}racetrackgym ships: {', '.join(sorted(maps))}")
    return maps[path.name]


def load_track(name_or_path: str | Path, *, surround_with_walls: bool = False) -> Track:
    """Parse a ``.track`` file, by path or by racetrackgym map name, into a ``Track``."""
    path = resolve_track_path(name_or_path)
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as err:
        raise TrackError(f"{path}: not a text track file (byte {err.start} is not UTF-8)") from err
    except OSError as err:
        raise TrackError(f"{path}: cannot be read: {err.strerror}") from err
    if "\x00" in text:
        raise TrackError(f"{path}: not a text track file (it holds NUL bytes)")
    grid = parse_track_text(text, source=str(path))
    if surround_with_walls:
        grid = np.pad(grid, 1, constant_values=WALL)
    return Track(name=path.stem, grid=grid, features=compute_features(grid))


MAX_CELLS = 4_000_000  # cells of a track: racetrackgym's largest map has 99,000


def parse_track_text(text: str, *, source: str = "<string>") -> np.ndarray:
    """The int8[H, W] cell grid of a track file's text; raises TrackError on bad input."""
    lines = text.splitlines()
    header = lines[0].split() if lines else []
    if len(header) != 3 or header[0] != "dim:" or not all(h.isascii() and h.isdigit() for h in header[1:]):
        raise TrackError(f"{source}:1:1: expected the header 'dim: HEIGHT WIDTH' (decimal digits)")
    height, width = int(header[1]), int(header[2])
    if height < 1 or width < 1:
        raise TrackError(f"{source}:1:1: height and width must be positive")
    if height * width > MAX_CELLS:
        raise TrackError(
            f"{source}:1:1: {height} x {width} cells, more than the {MAX_CELLS:,} a track may have"
        )
    rows = [line.rstrip() for line in lines[1:]]
    while len(rows) > height and not rows[-1]:
        rows.pop()
    if len(rows) != height:
        raise TrackError(f"{source}:{len(lines) + 1}:1: header says {height} rows, file has {len(rows)}")
    grid = np.empty((height, width), dtype=np.int8)
    for r, row in enumerate(rows):
        line_no = r + 2
        if len(row) != width:
            raise TrackError(
                f"{source}:{line_no}:{min(len(row), width) + 1}: row has {len(row)} cells, header says {width}"
            )
        unknown = set(row) - _CELL_CODES.keys()
        if unknown:
            c = min(row.index(char) for char in unknown)
            raise TrackError(f"{source}:{line_no}:{c + 1}: unknown cell character {row[c]!r}")
        grid[r] = np.frombuffer(row.translate(_CODE_BYTES).encode("ascii"), np.int8)
    if not (grid == START).any():
        raise TrackError(f"{source}: no start cell ('s')")
    if not (grid == GOAL).any():
        raise TrackError(f"{source}: no goal cell ('g')")
    return grid


def compute_features(grid: np.ndarray) -> np.ndarray:
    """int32[H, W, 11]: racetrackgym's ``Map.init_distances`` for every cell.

    Wall distance: steps along the direction to the first wall or off-map cell. Goal
    distance: (dx, dy, |dx| + |dy|) to the Manhattan-nearest goal cell, the first in
    row-major order on ties. Terminal (goal, wall) cells get zeros.
    """
    height, width = grid.shape
    rows, cols = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    features = np.zeros((height, width, N_FEATURES), dtype=np.int32)
    wall = np.pad(grid == WALL, 1, constant_values=True)  # off-map counts as wall
    for k, (dr, dc) in enumerate(WALL_DIRECTIONS):
        features[..., k] = _ray_lengths(wall, int(dr), int(dc))
    distance, goal_r, goal_c = _nearest_goal(grid)
    features[..., 8], features[..., 9], features[..., 10] = goal_r - rows, goal_c - cols, distance
    terminal = (grid == GOAL) | (grid == WALL)
    features[terminal] = 0
    return features


def _nearest_goal(grid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(distance, goal row, goal column) per cell of the Manhattan-nearest goal cell, the
    first in row-major order on ties (racetrackgym's loop over the goals keeps the first),
    in O(H W) instead of a pass per goal: the L1 transform is separable, so a sweep each
    way along every row finds each row's nearest goal, and a sweep each way down the
    columns the nearest over the rows. A candidate is one int64 key, distance * H W +
    goal row * W + goal column, so a minimum of keys is the nearest goal and its row-major
    tie-break at once, and a step further adds H W."""
    height, width = grid.shape
    n = height * width
    goal = grid == GOAL
    none = np.iinfo(np.int64).max // 4  # no goal (yet) in this direction
    row_key = np.full((height, width), none, np.int64)  # per row: |c - gc| * n + gc
    left = np.full(height, none, np.int64)
    for c in range(width):
        left = np.where(goal[:, c], c, left)
        row_key[:, c] = np.where(left < none, (c - left) * n + left, none)
    right = np.full(height, none, np.int64)
    for c in range(width - 1, -1, -1):
        right = np.where(goal[:, c], c, right)
        row_key[:, c] = np.minimum(row_key[:, c], np.where(right < none, (right - c) * n + right, none))
    rows = np.arange(height)[:, None]
    key = np.where(row_key < none, (row_key // n) * n + rows * width + row_key % n, none)
    best = key.copy()
    for r in range(1, height):  # goals in the rows above, one step more per row
        best[r] = np.minimum(best[r], np.where(best[r - 1] < none, best[r - 1] + n, none))
    below = key[-1].copy()
    for r in range(height - 2, -1, -1):  # goals in the rows below
        below = np.minimum(key[r], np.where(below < none, below + n, none))
        best[r] = np.minimum(best[r], below)
    return best // n, (best % n) // width, best % width


def _ray_lengths(wall: np.ndarray, dr: int, dc: int) -> np.ndarray:
    """int32[H, W]: steps from each cell along (dr, dc) to the first wall of the padded
    ``wall`` mask, by the recurrence d(cell) = 1 if wall(next) else 1 + d(next), swept
    against the direction (one vectorised row or column at a time)."""
    height, width = wall.shape[0] - 2, wall.shape[1] - 2
    dist = np.zeros(wall.shape, dtype=np.int32)
    if dr != 0:
        cols = slice(1 + dc, width + 1 + dc)
        for r in range(height, 0, -1) if dr == 1 else range(1, height + 1):
            dist[r, 1:-1] = np.where(wall[r + dr, cols], 1, 1 + dist[r + dr, cols])
    else:
        for c in range(width, 0, -1) if dc == 1 else range(1, width + 1):
            dist[1:-1, c] = np.where(wall[1:-1, c + dc], 1, 1 + dist[1:-1, c + dc])
    return dist[1:-1, 1:-1]
