import numpy as np
import pytest

from racetrack_jax import TrackError, load_track, shipped_maps
from racetrack_jax.track import GOAL, START, WALL, compute_features, parse_track_text


def test_named_maps_resolve_inside_racetrackgym():
    maps = shipped_maps()
    for name in ("maze", "river-deadend", "hansen-bigger", "barto-big", "barto-small"):
        assert name in maps and maps[name].suffix == ".track"
        assert "racetrackgym" in maps[name].parts
    track = load_track("maze")
    assert track.shape == (29, 30)
    assert len(track.free_cells) == 606 and len(track.start_cells) == 2 and len(track.goal_cells) == 2


def test_load_by_path_and_unknown_name(tmp_path):
    path = tmp_path / "tiny.track"
    path.write_text("dim: 2 4\ns..g\nxxxx\n")
    track = load_track(path)
    assert track.name == "tiny" and track.shape == (2, 4)
    with pytest.raises(TrackError, match="unknown map 'no-such-map'"):
        load_track("no-such-map")
    with pytest.raises(TrackError, match="no such track file"):
        load_track(tmp_path / "missing.track")


@pytest.mark.parametrize(
    "text, message",
    [
        ("dims: 1 2\nsg\n", r"bad\.track:1:1: expected the header"),
        ("dim: 2 2\nsg\n", r"bad\.track:3:1: header says 2 rows, file has 1"),
        ("dim: 1 3\nsg\n", r"bad\.track:2:3: row has 2 cells, header says 3"),
        ("dim: 2 2\nsg\n.x.\n", r"bad\.track:3:3: row has 3 cells"),
        ("dim: 1 3\ns?g\n", r"bad\.track:2:2: unknown cell character '\?'"),
        ("dim: 1 2\n.g\n", r"bad\.track: no start cell"),
        ("dim: 1 2\ns.\n", r"bad\.track: no goal cell"),
    ],
)
def test_malformed_tracks_name_file_line_and_column(tmp_path, text, message):
    path = tmp_path / "bad.track"
    path.write_text(text)
    with pytest.raises(TrackError, match=message):
        load_track(path)


def test_surround_with_walls():
    plain, walled = load_track("barto-small"), load_track("barto-small", surround_with_walls=True)
    assert walled.shape == (plain.shape[0] + 2, plain.shape[1] + 2)
    assert (walled.grid[0] == WALL).all() and (walled.grid[:, -1] == WALL).all()
    np.testing.assert_array_equal(walled.grid[1:-1, 1:-1], plain.grid)


def test_features_by_hand():
    grid = parse_track_text("dim: 3 4\nx...\ns.xg\n....\n")
    feats = compute_features(grid)
    # cell (1, 1): walls at distance 1 up-left (0,0), 2 right... goal (1,3) at dx=0, dy=2.
    np.testing.assert_array_equal(feats[1, 1, 8:], [0, 2, 2])
    # direction (-1,-1) from (1,1) hits the wall (0,0) after 1 step; (0,1) hits (1,2) after 1.
    assert feats[1, 1, 0] == 1 and feats[1, 1, 6] == 1
    # direction (1, 0) from (1,1): (2,1) free, (3,1) off-map -> 2.
    assert feats[1, 1, 4] == 2
    assert (feats[grid == GOAL] == 0).all() and (feats[grid == WALL] == 0).all()
    assert (grid == START).sum() == 1


def test_features_match_racetrackgym_on_thesis_maps():
    rtg_env = pytest.importorskip("racetrackgym.environment")
    from racetrackgym.argument_parser import RacetrackParser

    for name in ("maze", "river-deadend", "hansen-bigger", "barto-small"):
        ref = rtg_env.Environment(RacetrackParser().parse_args([name]))
        np.testing.assert_array_equal(np.array(ref.map.distances), load_track(name).features)


def test_max_speed_bound():
    track = load_track("maze")  # 29 x 30: 7 * 8 / 2 = 28 <= 28 and 8 * 9 / 2 = 36 > 28
    assert track.max_speed == (7, 7)


def test_binary_or_non_utf8_track_is_a_track_error(tmp_path):
    binary = tmp_path / "bin.track"
    binary.write_bytes(b"dim: 2 2\n\xff\xfe\n..\n")
    with pytest.raises(TrackError, match=r"bin.track: not a text track file \(byte 9 is not UTF-8\)"):
        load_track(binary)
    nul = tmp_path / "nul.track"
    nul.write_bytes(b"dim: 1 2\n\x00s\n")
    with pytest.raises(TrackError, match="NUL bytes"):
        load_track(nul)


def test_a_header_of_other_digits_or_too_many_cells_is_a_track_error():
    from racetrack_jax.track import parse_track_text

    with pytest.raises(TrackError, match="expected the header 'dim: HEIGHT WIDTH'"):
        parse_track_text("dim: ² 3\nxxx\n")
    with pytest.raises(TrackError, match="more than the"):
        parse_track_text("dim: 100000 100000\n")


def test_the_nearest_goal_is_racetrackgyms_first_nearest_on_any_grid():
    """The separable transform against racetrackgym's rule written out: a pass per goal in
    row-major order, a goal replacing the best only when strictly nearer."""
    rng = np.random.default_rng(0)
    for _ in range(200):
        height, width = rng.integers(1, 13, 2)
        grid = rng.choice([0, 1, 2, 3], (height, width), p=[0.5, 0.1, 0.2, 0.2]).astype(np.int8)
        grid[rng.integers(height), rng.integers(width)] = GOAL
        rows, cols = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
        best, dr, dc = np.full((height, width), 10**6), np.zeros_like(rows), np.zeros_like(rows)
        for goal_r, goal_c in np.argwhere(grid == GOAL):
            manhattan = np.abs(goal_r - rows) + np.abs(goal_c - cols)
            closer = manhattan < best
            best = np.where(closer, manhattan, best)
            dr, dc = np.where(closer, goal_r - rows, dr), np.where(closer, goal_c - cols, dc)
        live = (grid != GOAL) & (grid != 3)
        features = compute_features(grid)
        np.testing.assert_array_equal(features[..., 8:][live], np.stack([dr, dc, best], -1)[live])
        assert (features[~live] == 0).all()
