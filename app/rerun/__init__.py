"""Everything rerun: the recorder (an observer writing run.rrd and the live stream), its plane
drawing and blueprint, reading ``.rrd`` files back (``from ppg_viz.rerun.rrd import read_run``), and
serving rerun's web viewer. The viser pages never import the recorder (tests/test_layout.py).
"""
