"""The viser browser app: pick a pair, a checkpoint and a stage, click an image patch.

``python app.py`` starts it (see docs/APP.md). Modules, each one part of the app:

- :mod:`viz.app.assets`: the demo manifest (``assets/manifest.json``) and the command line's sources.
- :mod:`viz.app.cache`: traces on disk, keyed by the checkpoint file's content hash and the pair.
- :mod:`viz.app.worker`: one background thread for inference, t-SNE and recordings, with progress.
- :mod:`viz.app.jobs`: what that thread runs: traces (cached), the modality gap, recordings.
- :mod:`viz.app.state`: the app's state and the logic that needs no browser (clicks to patches, ...).
- :mod:`viz.app.scene`: the 3D scene of one checkpoint, per-stage geometry pre-computed on load.
- :mod:`viz.app.panels`: the GUI panels: image overlays, score maps, modality gap, metrics.
- :mod:`viz.app.server`: the viser server that ties them together.

Nothing here imports torch at import time: the page is up before the model code has loaded.
"""
