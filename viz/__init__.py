"""The visual debugger of B2-3Dnet: forward-hook probe, replayable traces and Rerun recordings.

Submodules (import what you need; this package imports nothing heavy on its own):

- :mod:`viz.probe`: :class:`~viz.probe.Probe`, forward hooks on a model's stages -> a trace.
- :mod:`viz.trace`: :class:`~viz.trace.Trace`, the typed NumPy record of one run; ``save`` / ``load``.
- :mod:`viz.correctness`: ground-truth correctness of coarse and fine matches (as far as a pair has it).
- :mod:`viz.user_inputs`: your own pairs (``--image --cloud --intrinsics``, ``--pairs LIST``) for the viewers.
- :mod:`viz.record`: one Rerun recording per (pair, checkpoint) with a ``stage`` timeline.
- :mod:`viz.gap`, :mod:`viz.mmd`: the modality gap across checkpoints (t-SNE + MMD, Figure 1b).
- :mod:`viz.train_log`: a ``b23d train --callback`` that logs training to Rerun.
- :mod:`viz.serve`: the browser viewer on 127.0.0.1.

``b23d`` never imports this package; ``python -m viz --help`` lists the commands.
"""
