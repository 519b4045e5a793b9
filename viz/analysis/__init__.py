"""Numbers measured over many pairs or checkpoints, from probes and traces.

- :mod:`viz.analysis.mmd`: the Maximum Mean Discrepancy estimator (Figure 1b's number).
- :mod:`viz.analysis.gap`: the modality gap across checkpoints (t-SNE and MMD of f_i' vs f_p'), cached.
- :mod:`viz.analysis.uncertainty_auroc`: do wrongly matched patches carry more variance (AUROC)?
- :mod:`viz.analysis.atlas_measure` / :mod:`viz.analysis.atlas`: the failure atlas, measured per pair
  (cached) and classified by the first stage that failed.

May import :mod:`b23d` and :mod:`viz.trace`; never :mod:`viz.rerun`, :mod:`viz.app`, :mod:`viz.cli`, rerun
or viser (how a result is shown is the front ends' business).
"""
