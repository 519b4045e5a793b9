"""The command layer: one module per command, each ``add_arguments(parser)`` and ``main(args) -> int``.

``python -m viz <command>`` (:mod:`viz.__main__`) imports the chosen one: :mod:`viz.cli.record`,
:mod:`viz.cli.gap`, :mod:`viz.cli.atlas`, :mod:`viz.cli.serve`; :mod:`viz.cli.uncertainty_auroc` is
``python -m viz.uncertainty_auroc``. A command parses its arguments, checks them and calls the packages
below; what it computes or draws lives there. A new command (``viz timeline``) gets a module here and a
line in :data:`viz.__main__.COMMANDS`.

May import everything below it: :mod:`b23d`, :mod:`viz.trace`, :mod:`viz.analysis`, :mod:`viz.rerun`
(:mod:`viz.app` is started by ``app.py`` at the repository root, not from here).
"""
