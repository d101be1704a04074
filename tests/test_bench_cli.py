import pytest

from experiments import bench


@pytest.mark.parametrize("name", sorted(bench.BENCHES))
def test_every_benchmark_parses_its_defaults(name):
    args = bench.parse_args([name])
    assert args.name == name and args.repeats >= 1 and args.w >= 0


@pytest.mark.parametrize(
    "argv", [["nope"], ["env", "--batch", "0"], ["esr", "--w", "-1"], ["env", "--noise", "2"]]
)
def test_bad_arguments_exit_2(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        bench.parse_args(argv)
    assert exc.value.code == 2
