"""Print the figures the README quotes from the lessons: each lesson's caption on the bundled batch.

The bundled batch is one kept epoch of an AntBulletEnv-v0 PPG run (``assets/demo_batch_ant.pt``);
every lesson re-runs its policy iterations from theta_old on this machine, as ``ppg-viz demo``
does, under the paper's bounds (u_b 0.2, l_b -0.2), and prints what its page's caption says.
Iteration 0 is exact on every machine (all 4000 points on the axis); after many iterations the
counts depend on the CPU's float rounding and may differ by a few between machines.

    python docs/lesson_figures.py
"""

from __future__ import annotations

import torch

from ppg_viz.lessons import LESSONS, load_demo_batch

PAPER_BOUNDS = {"upper": 0.2, "lower": -0.2}


def main() -> None:
    torch.set_num_threads(1)  # as ppg-viz demo runs its re-runs (--torch-threads 1)
    demo = load_demo_batch()
    print(f"{demo.env}, epoch {demo.epoch}, {demo.samples} samples; u_b 0.2, l_b -0.2")
    for lesson in LESSONS:
        print(f"{lesson.key}: {lesson.view(demo, **PAPER_BOUNDS).caption}")


if __name__ == "__main__":
    main()
