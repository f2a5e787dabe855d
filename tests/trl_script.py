"""A user's GRPO script on :mod:`ppg_viz.trl.toy`'s task, for tests/test_trl_process.py: it watches the
trainer with the default sink and ends in one of the ways a script ends.

    python tests/trl_script.py RUN_DIR HOW STEP

``HOW`` is ``kill`` (SIGKILL itself when optimizer step ``STEP`` ends: no goodbye at all) or
``raise`` (an exception out of ``train()`` at that step: interpreter exit closes the recording).
Before training it prints the recording process's pid; at each step's end, TRL's logged clip
ratios of that step as one JSON line.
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
        if state.global_step == self.step:
            if self.how == "kill":
                os.kill(os.getpid(), signal.SIGKILL)
            raise RuntimeError(f"the script's own error at step {self.step}")


def main(run_dir: Path, how: str, step: int) -> None:
    trainer = toy.trainer(run_dir.parent / "trainer", num_iterations=3, max_steps=step + 4)
    hook = plane_trl.watch(trainer, run_dir)
    assert hook is not None
    print(json.dumps({"recording_pid": hook.sink._process.pid}), flush=True)
    trainer.add_callback(Stop(how, step))
    trainer.train()


if __name__ == "__main__":
    main(Path(sys.argv[1]), sys.argv[2], int(sys.argv[3]))
