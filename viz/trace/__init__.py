"""One probed run of the model as NumPy arrays, what every viewer draws from.

- :mod:`viz.trace.probe`: :class:`~viz.trace.probe.Probe`, forward hooks on a model's stages -> a trace.
- :mod:`viz.trace.trace`: :class:`~viz.trace.trace.Trace`, the typed NumPy record of one run; ``save`` /
  ``load``.
- :mod:`viz.trace.correctness`: ground-truth correctness of coarse and fine matches (as far as a pair has
  it).
- :mod:`viz.trace.stages`: the model's stage names and the eight stages the viewers step through.
- :mod:`viz.trace.colors`: the colours the Rerun recordings and the app share.
- :mod:`viz.trace.checkpoints`: what the viewers add to :mod:`b23d.checkpoint` (a model with the digest of
  its bytes, a checkpoint's label).
- :mod:`viz.trace.user_inputs`: your own pairs (``--image --cloud --intrinsics``, ``--pairs LIST``) on the
  viewers' command lines.

May import :mod:`b23d` only (and NumPy / torch), never :mod:`viz.analysis`, :mod:`viz.rerun`,
:mod:`viz.app`, :mod:`viz.cli`, rerun or viser. :mod:`viz.trace.stages` and :mod:`viz.trace.colors` import
no torch, so the app can use them before the model code has loaded.
"""
