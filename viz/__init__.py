"""The visual debugger of B2-3Dnet: from the model's output to pixels, in packages that import downwards.

::

    b23d            the model, its outputs, checkpoints, data (never imports viz)
      ^
    viz.trace       one run as NumPy: probe -> Trace, judged by the ground truth; stages, colours,
      ^             the checkpoints and user pairs the viewers take
    viz.analysis    numbers over many pairs or checkpoints: modality gap (MMD, t-SNE), variance AUROC,
      ^             the failure atlas
    viz.rerun       Rerun output: per-pair recordings, the gap recording, the training logger, the viewer
      ^
    viz.app         the viser browser app (``python app.py``)
      ^
    viz.cli         the commands, one module each; ``python -m viz`` (:mod:`viz.__main__`) dispatches

A package imports only from those below it (and :mod:`b23d`); ``tests/test_imports.py`` checks that
there are no import circles and that ``b23d`` never imports ``viz``. Two modules at the top keep names
users type: :mod:`viz.train_log` (``--callback viz.train_log:RerunTrainLogger``) and
:mod:`viz.uncertainty_auroc` (``python -m viz.uncertainty_auroc``). This package imports nothing heavy on
its own: import the module you need.
"""
