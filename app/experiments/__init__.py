"""The paper's experimental section as commands: ``grid`` (many runs on Ray), ``eval`` (Table 1's
100-episode evaluation) and ``report`` (Table 1, Figures 3-6 and a grid recording).

Entry points are in :mod:`ppg_viz.experiments.commands`; the run folders they read and write are
ordinary ``ppg-viz train`` folders (docs/recording.md), the maths is docs/algorithms.md's.
"""
