"""The parts behind :class:`ppg_viz.PlaneLogger` (:mod:`ppg_viz.api`): its inputs' checks, the
distributions' per-sample quantities, a roll-out's state, the two kinds of snapshot, and the
run folder it writes."""
