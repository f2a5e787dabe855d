"""The guided lessons of ``ppg-viz demo``: the engine (the bundled batch and its cached re-runs),
the view model, the six builders with their markdown texts, and the viser page.

The public names are re-exported here (``from ppg_viz.lessons import LESSONS, load_demo_batch``).
Importing this package loads no viser: the page is :mod:`ppg_viz.lessons.page`.
"""

from .builders import LESSONS, lesson_by_key, lesson_list
from .engine import (
    DEMO_BATCH_PATH,
    LESSON_ITERATIONS,
    DemoBatch,
    IterationRun,
    load_demo_batch,
)
from .views import Lesson, PlaneView, clipped_masks

__all__ = [
    "DEMO_BATCH_PATH",
    "LESSONS",
    "LESSON_ITERATIONS",
    "DemoBatch",
    "IterationRun",
    "Lesson",
    "PlaneView",
    "clipped_masks",
    "lesson_by_key",
    "lesson_list",
    "load_demo_batch",
]
