"""Everything that writes or serves Rerun recordings.

- :mod:`viz.rerun.record`: one recording per (pair, checkpoint) with a ``stage`` timeline.
- :mod:`viz.rerun.gap`: the modality gap of several checkpoints over a ``checkpoint`` timeline.
- :mod:`viz.rerun.train_log`: a ``b23d train --callback`` that logs training over a ``step`` timeline.
- :mod:`viz.rerun.serve`: Rerun's browser viewer on 127.0.0.1.

A recording of a training run watched while it trains (``viz timeline``) belongs here too, beside
:mod:`viz.rerun.train_log` (it would read the run folder through :mod:`b23d.run_folder`), with its command
in :mod:`viz.cli`.

May import :mod:`b23d`, :mod:`viz.trace`, :mod:`viz.analysis` and rerun; never :mod:`viz.app`,
:mod:`viz.cli` or viser.
"""
