"""Compatibility name: ``python -m viz.uncertainty_auroc`` is the command's name from before the viz
packages (scripts/evaluate_synth_benchmark.sh, docs/RESULTS.md), kept so that it still runs. It runs
:func:`viz.cli.uncertainty_auroc.main`; the measurement is :mod:`viz.analysis.uncertainty_auroc`. Nothing
else belongs here."""

from viz.cli.uncertainty_auroc import main

if __name__ == "__main__":
    raise SystemExit(main())
