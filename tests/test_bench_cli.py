import json

import pytest

from experiments.bench.__main__ import MEASUREMENTS, main, parse_args


@pytest.mark.parametrize("name", sorted(MEASUREMENTS))
def test_every_benchmark_parses_its_defaults(name):
    args = parse_args([name])
    assert args.name == name and args.repeats >= 1 and args.map == "maze"


@pytest.mark.parametrize(
    "argv",
    [
        ["nope"],
        ["env", "--batch", "0"],
        ["esr", "--w", "-1"],
        ["esr", "--episodes", "150"],
        ["env", "--noise", "2"],
        ["replay", "--log-capacity", "40"],
        ["env", "--log-capacity", "12"],  # another measurement's option
        ["env", "--seconds", "inf"],
        ["env", "--seconds", "nan"],
        ["env", "--sec", "1"],  # no abbreviated flags
        ["env", "--out", "{file}"],
    ],
)
def test_bad_arguments_exit_2(argv, capsys, tmp_path):
    (tmp_path / "file").write_text("a file")
    with pytest.raises(SystemExit) as exc:
        parse_args([a.replace("{file}", str(tmp_path / "file")) for a in argv])
    assert exc.value.code == 2 and "error:" in capsys.readouterr().err


def test_a_setting_the_library_refuses_is_one_error_line_before_any_timing(tmp_path, capsys):
    """bench train's 5-seed EIDP run would run no stage in 100 episodes: RunConfig's
    ValueError, as one error line and exit 2, before the timed rounds, and no JSON."""
    assert main(["train", "--run-episodes", "100", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(
        "python -m experiments.bench: error: method 'eidp' would never"
    )
    assert not list(tmp_path.iterdir())


def test_replay_benchmark_writes_its_figures(tmp_path):
    assert main(["replay", "--log-capacity", "10", "--repeats", "1", "--out", str(tmp_path)]) == 0
    result = json.loads((tmp_path / "bench-replay.json").read_text())
    assert result["capacity"] == 1024 and result["ours_seconds_per_cycle"] > 0


def test_scaling_experiment_refuses_a_bad_budget():
    from experiments import scaling

    with pytest.raises(SystemExit) as exc:
        scaling.main(["--episodes", "150"])
    assert exc.value.code == 2


def test_kernels_per_iteration_counts_the_loop_body():
    import jax
    import jax.numpy as jnp

    from experiments.bench.harness import kernels_per_iteration

    x = jnp.ones((64, 64))
    compiled = lambda f: kernels_per_iteration(jax.jit(f).lower(x).compile())
    one = compiled(lambda x: jax.lax.fori_loop(0, 10, lambda i, x: x * 2.0, x))
    more = compiled(lambda x: jax.lax.fori_loop(0, 10, lambda i, x: jnp.sort(x @ x, axis=0) + x.sum(), x))
    assert compiled(lambda x: x @ x) == 0  # no loop
    assert 1 <= one < more
