"""The viser browser app: pick a pair, a checkpoint and a stage, click an image patch; one view per tab.

``python app.py`` starts it (see docs/APP.md). Modules, each one part of the app:

- :mod:`viz.app.server`: the viser server, the token check and a session per browser tab, wired together.
- :mod:`viz.app.session`: one tab's view: its state, controls, scenes and panels, and their callbacks.
- :mod:`viz.app.state`: a view's choices and the logic that needs no browser (clicks to patches, ...).
- :mod:`viz.app.controls`: the GUI layout of a view (control folders, the inspector window).
- :mod:`viz.app.selection`: the clicked image patch and what it matches.
- :mod:`viz.app.layout`: comparison layouts and camera poses.
- :mod:`viz.app.scene` / :mod:`viz.app.textures`: the 3D scene of one checkpoint, the picture per stage.
- :mod:`viz.app.panels`: the inspector's panels: image overlays, modality gap, metrics.
- :mod:`viz.app.scores`: the Scores tab: the score maps with their axes and colour bar, a patch's list.
- :mod:`viz.app.results`: what every tab shares, computed once (traces, demo metrics, gap results).
- :mod:`viz.app.recording`: the Rerun box: a pair's recording written in the background.
- :mod:`viz.app.jobs` / :mod:`viz.app.worker`: what the background thread runs, and the thread.
- :mod:`viz.app.cache`: traces and metrics on disk, keyed by the loaded checkpoint bytes' digest.
- :mod:`viz.app.assets`: the demo manifest (``assets/manifest.json``) and the command line's sources.

Nothing here imports torch at import time: the page is up before the model code has loaded.
"""
