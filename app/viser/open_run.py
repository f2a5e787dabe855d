"""``ppg-viz open RUN_DIR``: a finished (or running) run folder in viser, to browse its epochs and use the lab.

The "epochs" tab reads ``progress.csv`` for the per-epoch curves and ``run.rrd`` for the
plane: an epoch whose full cloud the recording kept shows its snapshots iteration by
iteration; the others show their scalars only. The "what-if lab" tab is the same lab as
in the live control room, on the folder's kept batches.
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pandas as pd

from ppg_core.algorithms import algorithm
from ppg_core.run_files import check_run_dir

from ..palette import KL_COLOURS, OBJECTIVE_COLOURS
from ..plane_geometry import PlaneLines
from ..rerun.rrd import RrdError, read_run
from .lab import WhatIfLab
from .pages import ViserPage, stop_server
from .plane_plot import add_curves, add_plane, css, show_plane
from .plane_scene import PlaneScene

DEFAULT_PORT = 8080


class RunBrowser(ViserPage):
    """A viser server showing one run folder."""

    def __init__(self, run_dir: Path, *, host: str = "127.0.0.1", port: int = DEFAULT_PORT) -> None:
        saved = check_run_dir(run_dir)
        self.config = saved.get("config", saved)
        self.run_dir = run_dir
        super().__init__(host, port, "ppg-viz run")
        progress_path = run_dir / "progress.csv"
        self.progress = pd.read_csv(progress_path) if progress_path.is_file() else pd.DataFrame()
        self.snapshots: pd.DataFrame | None = None
        self.loaded = threading.Event()
        self.plane_scene = PlaneScene(self.server)  # the selected snapshot, large in the canvas
        self._build()
        # Not a daemon: rerun's reader is native code, which must end before the interpreter does.
        self._reader = threading.Thread(target=self._read_recording, name="read-rrd")
        self._reader.start()

    def _build(self) -> None:
        gui = self.server.gui
        algo, env = self.config.get("algo", "?"), self.config.get("env", "?")
        gui.add_markdown(f"## {algo} on {env}\nrun folder `{self.run_dir}`, {len(self.progress)} epochs")
        tabs = gui.add_tab_group()
        with tabs.add_tab("epochs"):
            last = max(len(self.progress) - 1, 1)
            self.epoch_input = gui.add_slider("epoch", min=0, max=last, step=1, initial_value=0)
            self.iteration_input = gui.add_slider("iteration", min=0, max=1, step=1, initial_value=0)
            self.epoch_text = gui.add_markdown("")
            self.plane = add_plane(gui, "advantage-policy plane", self._lines())
            self.returns_plot = add_curves(gui, "average return per epoch", ("return",),
                                           (css(OBJECTIVE_COLOURS["all"]),), x_label="epoch")  # fmt: skip
            self.kl_plot = add_curves(gui, "KL and policy steps per epoch", ("k1 at the stop", "exact KL"),
                                      (css(KL_COLOURS["k1"]), css(KL_COLOURS["exact"])), x_label="epoch")  # fmt: skip
        with tabs.add_tab("what-if lab"):
            self.lab = WhatIfLab(gui, self.run_dir)
        if not self.progress.empty:
            epochs = self.progress["Epoch"].to_numpy(dtype=np.float64)
            self.returns_plot.data = (epochs, self.progress["AverageEpRet"].to_numpy(dtype=np.float64))
            self.kl_plot.data = (
                epochs,
                self.progress["KL"].to_numpy(dtype=np.float64),
                self.progress["KLExact"].to_numpy(dtype=np.float64),
            )
        self.epoch_input.on_update(lambda _: self.show_epoch())
        self.iteration_input.on_update(lambda _: self.show_epoch())
        self.show_epoch()

    def _lines(self) -> PlaneLines:
        config = self.config
        return PlaneLines.of_run(
            algorithm(config.get("algo", "ppg")).clip_rule,
            float(config.get("upper", 0.2)),
            float(config.get("lower", -0.2)),
            float(config.get("clip_ratio", 0.2)),
        )

    def _read_recording(self) -> None:
        path = self.run_dir / "run.rrd"
        try:
            self.snapshots = read_run(path).points if path.is_file() else pd.DataFrame()
        except RrdError:
            self.snapshots = pd.DataFrame()
        self.show_epoch()
        self.loaded.set()

    def kept_plane_epochs(self) -> list[int]:
        if self.snapshots is None or self.snapshots.empty:
            return []
        return sorted({int(epoch) for epoch in self.snapshots["epoch"]})

    def show_epoch(self) -> None:
        """Show the selected epoch's row and, if run.rrd keeps its cloud, the selected iteration."""
        epoch = int(self.epoch_input.value)
        lines: list[str] = []
        if not self.progress.empty and epoch < len(self.progress):
            row = self.progress.iloc[epoch]
            lines.append(
                f"**epoch {epoch}**: return {row['AverageEpRet']:.1f} over {int(row['Episodes'])} episodes, "
                f"{int(row['StopIter'])} policy steps{' (early stop)' if bool(row['EarlyStopped']) else ''}, "
                f"KL {row['KL']:+.4f}, exact {row['KLExact']:.4f}, entropy {row['Entropy']:.3f}"
            )
        if self.snapshots is None:
            lines.append("reading run.rrd ...")
        else:
            rows = self.snapshots[self.snapshots["epoch"] == epoch] if not self.snapshots.empty else self.snapshots
            if rows.empty:
                kept = self.kept_plane_epochs()
                shown = ", ".join(map(str, kept[:12])) + (" ..." if len(kept) > 12 else "")
                lines.append(f"run.rrd keeps the full cloud of epochs {shown or 'none'}: pick one of them")
            else:
                rows = rows.sort_values("iteration")
                if self.iteration_input.max != max(len(rows) - 1, 1):
                    self.iteration_input.max = max(len(rows) - 1, 1)
                row = rows.iloc[min(int(self.iteration_input.value), len(rows) - 1)]
                show_plane(self.plane, row["advantage"], row["log_ratio"], self._lines())
                self.plane_scene.show(row["advantage"], row["log_ratio"], self._lines(), None)
                lines.append(f"iteration {int(row['iteration'])} of {int(rows['iteration'].max())}")
        self.epoch_text.content = "\n\n".join(lines)

    def stop(self) -> None:
        self._reader.join()
        self.lab.close()
        stop_server(self.server)
