"""A user's GRPO script on :mod:`ppg_viz.trl.toy`'s task, for tests/test_trl_process.py: it watches the
trainer with the default sink and ends in one of the ways a script ends.

    python tests/trl_script.py RUN_DIR HOW STEP

``HOW`` is ``kill`` (SIGKILL itself when optimizer step ``STEP`` ends: no goodbye at all),
``raise`` (an exception out of ``train()`` at that step: interpreter exit closes the recording)
or ``end`` (``STEP`` steps, to the end: under ``torch.distributed.run``, one process per rank).
At each step's end it prints TRL's logged clip ratios of that step as one JSON line.
"""

from __future__ import annotations

import json
import os
import signal
import sys
from pathlib import Path
from typing import Any

from transformers import TrainerCallback

from ppg_viz import trl as plane_trl
from ppg_viz.trl import toy


class Stop(TrainerCallback):  # type: ignore[misc]
    def __init__(self, how: str, step: int) -> None:
        self.how, self.step = how, step

    def on_log(self, args: Any, state: Any, control: Any, logs: dict[str, Any] | None = None, **kwargs: Any) -> None:
        if logs and "clip_ratio/low_mean" in logs:
            print(json.dumps({"step": state.global_step, **{k: v for k, v in logs.items() if "clip" in k}}), flush=True)

    def on_step_end(self, args: Any, state: Any, control: Any, **kwargs: Any) -> None:
        if state.global_step == self.step and self.how != "end":
            if self.how == "kill":
                os.kill(os.getpid(), signal.SIGKILL)
            raise RuntimeError(f"the script's own error at step {self.step}")


def main(run_dir: Path, how: str, step: int) -> None:
    rank = os.environ.get("RANK", "0")
    steps = step if how == "end" else step + 4
    trainer = toy.trainer(run_dir.parent / f"trainer-{rank}", num_iterations=3, max_steps=steps)
    hook = plane_trl.watch(trainer, run_dir)
    assert (hook is not None) == trainer.accelerator.is_main_process, "rank 0 records, the others run untouched"
    trainer.add_callback(Stop(how, step))
    trainer.train()
    if how == "end" and "RANK" in os.environ:
        # torch 2.13's gloo process group aborts a rank in its C++ exit handlers ("terminate called
        # without an active exception") in about 1 run in 6 on 2 CPU processes, with or without
        # ppg-viz: end each rank here, its recording closed already at training's end.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)


if __name__ == "__main__":
    main(Path(sys.argv[1]), sys.argv[2], int(sys.argv[3]))
