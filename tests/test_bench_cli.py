import json

import pytest

from experiments import bench


@pytest.mark.parametrize("name", sorted(bench.BENCHES))
def test_every_benchmark_parses_its_defaults(name):
    args = bench.parse_args([name])
    assert args.name == name and args.repeats >= 1 and args.w >= 0


@pytest.mark.parametrize(
    "argv",
    [
        ["nope"],
        ["env", "--batch", "0"],
        ["esr", "--w", "-1"],
        ["env", "--noise", "2"],
        ["scaling", "--episodes", "150"],
        ["replay", "--log-capacity", "40"],
    ],
)
def test_bad_arguments_exit_2(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        bench.parse_args(argv)
    assert exc.value.code == 2


def test_per_measurement_defaults():
    assert bench.parse_args(["train"]).map == "maze"
    args = bench.parse_args(["scaling"])
    assert (args.map, args.noise, args.episodes, args.seeds) == ("barto-small", 0.1, 3000, 4)
    assert bench.parse_args(["scaling", "--map", "maze"]).map == "maze"


def test_replay_benchmark_writes_its_figures(tmp_path):
    assert bench.main(["replay", "--log-capacity", "10", "--repeats", "1", "--out", str(tmp_path)]) == 0
    result = json.loads((tmp_path / "bench-replay.json").read_text())
    assert result["capacity"] == 1024 and result["ours_seconds_per_cycle"] > 0
    assert "flashbax" in result or result["flashbax_new_item_gets_max_priority"] is True
