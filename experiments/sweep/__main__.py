"""``python -m experiments.sweep``: the sweep's command line with the report at its end. The
one module that joins the two: the report reads the sweep's folders, so the rest of
``experiments.sweep`` does not import it."""

from experiments.report import build_report
from experiments.sweep import cli


def main(argv=None) -> int:
    return cli.main(argv, report=build_report)


if __name__ == "__main__":
    raise SystemExit(main())
