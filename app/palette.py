"""One palette for every view (rerun and the control room), so a class looks the same everywhere."""

from __future__ import annotations

from typing import Final

from ppg_core.plane import PointClass

Rgba = tuple[int, int, int, int]

# Quadrant colours: the desired directions (Q1, Q3) in the objective's green and blue,
# the penalised ones (Q2, Q4) in warm colours; clipped points keep their hue, paler.
CLASS_COLOURS: Final[dict[int, Rgba]] = {
    PointClass.Q1: (46, 160, 67, 255),
    PointClass.Q1_CLIPPED: (160, 215, 170, 255),
    PointClass.Q2: (230, 120, 30, 255),
    PointClass.Q3: (40, 100, 220, 255),
    PointClass.Q3_CLIPPED: (160, 185, 240, 255),
    PointClass.Q4: (200, 50, 160, 255),
    PointClass.AXIS: (130, 130, 130, 255),
    PointClass.Q2_CLIPPED: (245, 195, 150, 255),
}

# The paper's Fig. 1: green for A >= 0, blue for A < 0, red for all.
OBJECTIVE_COLOURS: Final[dict[str, Rgba]] = {
    "pos": (46, 160, 67, 255),
    "neg": (40, 100, 220, 255),
    "all": (220, 40, 40, 255),
}
# Fig. 1 middle: green for the approximate KL, red for the exact one.
KL_COLOURS: Final[dict[str, Rgba]] = {
    "k1": (46, 160, 67, 255),
    "mean_d": (150, 150, 150, 255),
    "k3": (230, 160, 30, 255),
    "exact": (220, 40, 40, 255),
    "exact_reverse": (160, 60, 60, 255),
    "target": (90, 90, 90, 255),
}
# An epoch's episode returns: the mean dark, the min and max about it pale.
RETURN_COLOURS: Final[dict[str, Rgba]] = {
    "mean": (30, 30, 30, 255),
    "min": (170, 170, 170, 255),
    "max": (170, 170, 170, 255),
}
CLIP_LINE: Final[Rgba] = (30, 30, 200, 255)
CLIP_REGION: Final[Rgba] = (60, 90, 230, 70)
REFERENCE_LINE: Final[Rgba] = (120, 120, 120, 110)
AXIS_LINE: Final[Rgba] = (90, 90, 90, 255)
