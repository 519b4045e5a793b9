"""Compatibility name: ``b23d train --callback viz.train_log:RerunTrainLogger``, the spec from before the viz
packages, which users may have typed or stored in scripts. The logger is :mod:`viz.rerun.train_log`'s
(``--callback viz.rerun.train_log:RerunTrainLogger``); this module only re-exports it. Nothing else belongs
here."""

from viz.rerun.train_log import RerunTrainLogger

__all__ = ["RerunTrainLogger"]
