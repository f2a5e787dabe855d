"""The ``ppg-viz`` command: ``train``, ``replay``, ``open``, ``demo``, ``grid``, ``eval`` and ``report``, as tyro subcommands.

Bad input gets one line on stderr naming the problem and the fix, and exit code 2; nothing
is written before every check has passed. Every serving command takes the same serve options
(:class:`ppg_viz.serving.ServeOptions`) and ends the same way (:func:`ppg_viz.serving.serve_until_done`):
Ctrl-C, SIGTERM or ``--serve-secs`` stop every server it started, and the exit code is 0
(130 when a training run is interrupted, 3 when an env worker process died under it, 4 when its
run folder could not be written: one line on stderr says what happened, and ``--resume``
continues from the last checkpoint; :mod:`ppg_viz.exit_codes` defines them all).

The four interactive commands' dataclasses, their flags documented field by field for
``--help``, and their checks of bad input are here side by side; grid, eval and report have
theirs in :mod:`ppg_viz.experiments.commands`.
"""

from __future__ import annotations

import dataclasses
import re
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import tyro

from ppg_core.config import ConfigError, TrainConfig
from ppg_core.envs import EnvError, check_env_id
from ppg_core.run_files import RunFiles, RunFolderError, default_run_dir

from .exit_codes import EXIT_ENV_WORKER_DIED, EXIT_INTERRUPTED, EXIT_OK, EXIT_RUN_FOLDER
from .experiments.commands import EvalCommand, GridCommand, ReportCommand
from .serving import (
    ServeError,
    ServeOptions,
    Server,
    announce,
    fail,
    interruptible,
    loopback_warning,
    serve_until_done,
    stop_all,
)

if TYPE_CHECKING:
    from ppg_core.records import EventKind
    from ppg_core.trainer import Trainer

    from .rerun.viewer import RerunWebViewer

COMMANDS = ("train", "replay", "open", "demo", "grid", "eval", "report")


def warn_if_public(host: str) -> None:
    warning = loopback_warning(host)
    if warning:
        print(warning, file=sys.stderr)


def moved_port(asked: int, got: int) -> str | None:
    return None if asked == got else f"port {asked} was taken: using {got}"


@dataclass(frozen=True)
class RerunPorts:
    """Where rerun's web viewer listens."""

    port: int = 9876
    """rerun's gRPC port (the next free one above it if taken)."""
    web_port: int = 9090
    """The web viewer page's port (the next free one above it if taken)."""
    server_memory_limit: str = "2GB"
    """What the rerun server buffers for pages opened later (rerun's units: 500MB, 4GB, 2GiB, 25%); past it
    the oldest data goes from the live view, never from run.rrd."""

    def check(self) -> None:
        if not MEMORY_LIMIT.fullmatch(self.server_memory_limit):
            fail(
                f"--server-memory-limit {self.server_memory_limit!r} is not a size: give a number with a unit "
                "(500MB, 4GB, 2GiB) or a share of the machine's memory (25%)"
            )


MEMORY_LIMIT = re.compile(r"\d+(\.\d+)?\s*([kMGT]i?B|B|%)")


def start_viewer(
    serve: ServeOptions,
    ports: RerunPorts,
    *,
    files: list[Path] | None = None,
    page_files: list[Path] | None = None,
    hint: str = "",
) -> RerunWebViewer:
    """Start rerun's web viewer where the options say, saying so when it is not loopback."""
    from .rerun.viewer import RerunWebViewer

    warn_if_public(serve.host)
    ports.check()
    try:
        return RerunWebViewer.start(
            host=serve.host,
            grpc_port=ports.port,
            web_port=ports.web_port,
            files=files,
            page_files=page_files,
            memory_limit=ports.server_memory_limit,
        )
    except ServeError as error:
        fail(f"{error}{hint}")


def announce_viewer(viewer: RerunWebViewer, serve: ServeOptions, ports: RerunPorts, what: str) -> None:
    moved = None
    if (viewer.grpc_port, viewer.web_port) != (ports.port, ports.web_port):
        moved = f"ports {ports.port}/{ports.web_port} were taken: using {viewer.grpc_port}/{viewer.web_port}"
    announce(what, viewer.url, open_browser=serve.open, moved=moved)


def say_lost(trainer: Trainer, kind: EventKind, message: str) -> None:
    """A part of the live view died under a run that goes on, or missed the run's end: one
    line, and an event."""
    print(f"ppg-viz: {message}", file=sys.stderr, flush=True)
    trainer.note(kind, message)


@dataclass(frozen=True)
class TrainCommand:
    """Train VPG, PPO, PPG, PPG-NCLIP or PPO-NCLIP and watch the advantage-policy plane in a browser."""

    config: tyro.conf.OmitArgPrefixes[TrainConfig]
    serve: tyro.conf.OmitArgPrefixes[ServeOptions] = dataclasses.field(default_factory=ServeOptions)
    ports: tyro.conf.OmitArgPrefixes[RerunPorts] = dataclasses.field(default_factory=RerunPorts)
    viewer: bool = True
    """Serve rerun's web viewer live (--no-viewer for a headless run; run.rrd is written either way)."""
    plane_first_epochs: int = 3
    """run.rrd keeps the full point cloud of every snapshot of the first epochs ..."""
    plane_every: int = 50
    """... and of every k-th epoch after (every scalar of every snapshot is always kept)."""
    plane_max_points: int | None = None
    """Keep at most this many points per snapshot (an even subsample). Default: all."""
    control_room: bool = True
    """Serve the viser control room (pause, step, steer the bounds) beside rerun's view (--no-control-room not to)."""
    control_port: int = 8080
    """The control room's port (the next free one above it if taken)."""
    robot: bool = True
    """Render the recorded training episodes into the robot panels (--no-robot not to; --robot-every and
    --robot-frames set which epochs and how many steps)."""

    def check(self) -> Path:
        """Every check before anything is written; returns the run folder."""
        config = self.config
        try:
            config.validate()
            check_env_id(config.env)
        except (ConfigError, EnvError) as error:
            fail(str(error))
        for name in ("plane_first_epochs", "plane_every"):
            if getattr(self, name) <= 0:
                fail(f"--{name.replace('_', '-')} must be positive, got {getattr(self, name)}")
        if self.plane_max_points is not None and self.plane_max_points <= 0:
            fail(f"--plane-max-points must be positive, got {self.plane_max_points}")
        run_dir = config.resume if config.resume is not None else (config.out or default_run_dir(config))
        assert run_dir is not None
        return run_dir

    def run(self) -> int:
        # Bad input is said before torch, rerun and the simulators load (a second or two): with
        # --no-viewer too, and before anything is started or written.
        self.ports.check()
        config, run_dir = self.config, self.check()

        from .rerun.live import LiveView, quiet_rerun_logs

        quiet_rerun_logs()  # before rerun's bindings load: they read RUST_LOG once
        from ppg_core.control import Control
        from ppg_core.records import QueuedObserver
        from ppg_core.settings import KeepSchedule
        from ppg_core.trainer import Trainer

        from .progress import TerminalProgress
        from .rerun.recorder import PlaneBudget, RerunRecorder
        from .robot import RobotRenderer

        servers: list[Server] = []
        viewer = start_viewer(self.serve, self.ports, hint=" (train without it: --no-viewer)") if self.viewer else None
        live = LiveView(viewer, run_dir / "run.rrd") if viewer is not None else None
        if live is not None:
            servers.append(live)
        budget = PlaneBudget(KeepSchedule(self.plane_first_epochs, self.plane_every), self.plane_max_points)
        recorder = RerunRecorder(run_dir / "run.rrd", live=live, budget=budget)
        control = Control()
        observers: list[Any] = [TerminalProgress()]
        room = None
        if self.control_room:
            from .viser.control_room import ControlRoom

            try:
                room = ControlRoom(control, host=self.serve.host, port=self.control_port)
            except ServeError as error:
                stop_all(servers, EXIT_OK)
                fail(str(error))
            servers.append(room)
            observers.append(room)
        renderer = None
        if self.robot and config.robot_every > 0:
            sinks = [room.show_robot_clip] if room is not None else []
            renderer = RobotRenderer(
                recorder.log_frame, every_epochs=config.robot_every, frames=config.robot_frames, pose_sinks=sinks
            )
            observers.append(renderer)
        observers.append(QueuedObserver(recorder))
        try:
            trainer = Trainer(
                config, run_dir=run_dir, observers=observers, control=control, resume=config.resume is not None
            )
        except RunFolderError as error:
            # A folder that cannot be written is the disk's fault, not bad input: the same exit
            # code as when it fails mid-run (a RunFolderError is a ConfigError, so caught first).
            stop_all(servers, EXIT_OK)
            print(f"ppg-viz: {error}", file=sys.stderr)
            return EXIT_RUN_FOLDER
        except ConfigError as error:
            stop_all(servers, EXIT_OK)
            fail(str(error))
        if viewer is not None and live is not None:
            announce_viewer(viewer, self.serve, self.ports, "live view")
            live.say = trainer.note
        if renderer is not None:
            renderer.on_lost = lambda message: say_lost(trainer, "robot_view_lost", message)
            renderer.on_cut = lambda message: say_lost(trainer, "robot_clip_cut", message)
        if room is not None:
            print(f"control room: {room.url}", flush=True)
        try:
            with interruptible():
                result = trainer.run()
        except KeyboardInterrupt:
            resume = f"; continue with: ppg-viz train --resume {run_dir}" if trainer.epoch else ""
            print(f"\ninterrupted: {trainer.kept()}{resume}", file=sys.stderr)
            stop_all(servers, EXIT_INTERRUPTED)
            return EXIT_INTERRUPTED
        keep_serving = self.serve.serve_secs is not None or sys.stdin.isatty()
        if live is not None and result.status == "finished" and keep_serving and not live.lost:
            print(f"training done; the view stays at {live.viewer.url} until Ctrl-C", flush=True)
            serve_until_done(servers, self.serve.serve_secs, alive=live.serving)
        else:
            stop_all(servers, EXIT_OK)
        if result.status == "env_worker_died":
            resume = f": continue with: ppg-viz train --resume {run_dir}" if result.epochs_done else ""
            print(f"ppg-viz: {result.reason}{resume}", file=sys.stderr)
            return EXIT_ENV_WORKER_DIED
        if result.status == "run_folder":
            print(f"ppg-viz: {result.reason}", file=sys.stderr)
            return EXIT_RUN_FOLDER
        if result.status == "non_finite":
            last = f"the last good checkpoint is {run_dir}/checkpoints/last.pt"
            kept = last if result.epochs_done else trainer.kept()  # before epoch 0 ended there is none
            fail(
                f"stopped at epoch {result.epochs_done}: {result.reason}; {kept} "
                "(lower --pi-lr or check the env's observations and rewards)"
            )
        print(
            f"done: {result.epochs_done} epochs in {run_dir} (run.rrd, progress.csv, checkpoints/); replay: ppg-viz replay {run_dir / 'run.rrd'}"
        )
        return EXIT_OK


@dataclass(frozen=True)
class ReplayCommand:
    """Serve rerun's web viewer for saved runs: ppg-viz replay runs/A/run.rrd [runs/B/run.rrd ...]."""

    files: tyro.conf.Positional[tuple[Path, ...]]
    """One or more .rrd files (several open side by side, e.g. PPG against PPO)."""
    serve: tyro.conf.OmitArgPrefixes[ServeOptions] = dataclasses.field(default_factory=ServeOptions)
    ports: tyro.conf.OmitArgPrefixes[RerunPorts] = dataclasses.field(default_factory=RerunPorts)

    def run(self) -> int:
        from .rerun.compact import compacted_copy
        from .rerun.rrd import RrdError, check_rrd, readable_path

        if not self.files:
            fail("give at least one .rrd file: ppg-viz replay runs/<run>/run.rrd")
        paths = []
        for path in self.files:
            try:
                check = check_rrd(path)
            except RrdError as error:
                fail(str(error))
            if check.truncated:
                print(
                    f"warning: {path} is cut after {check.whole_bytes} of {check.total_bytes} bytes "
                    f"({check.messages} whole messages): replaying those, the last {check.total_bytes - check.whole_bytes} bytes are dropped",
                    file=sys.stderr,
                )
            paths.append(readable_path(check))
        with tempfile.TemporaryDirectory(prefix="ppg-viz-replay-") as folder:
            served = [compacted_copy(path, Path(folder) / f"{index}-{path.name}") for index, path in enumerate(paths)]
            viewer = start_viewer(self.serve, self.ports, page_files=served)
            announce_viewer(viewer, self.serve, self.ports, f"replaying {len(paths)} file(s)")
            return serve_until_done([viewer], self.serve.serve_secs, alive=lambda: viewer.process.poll() is None)


def use_torch_threads(threads: int) -> None:
    if threads <= 0:
        fail(f"--torch-threads must be positive, got {threads}")
    import torch

    torch.set_num_threads(threads)


@dataclass(frozen=True)
class OpenCommand:
    """Browse a run folder's epochs and re-run its kept epochs in the what-if lab: ppg-viz open runs/<run>."""

    run_dir: tyro.conf.Positional[Path]
    """The folder a ppg-viz train run wrote (config.json, progress.csv, run.rrd, batches/)."""
    serve: tyro.conf.OmitArgPrefixes[ServeOptions] = dataclasses.field(default_factory=ServeOptions)
    port: int = 8080
    """The page's port (the next free one above it if taken)."""
    torch_threads: int = 1
    """Threads torch uses for the page's re-runs. One: the browser that draws the page shares the machine, and
    torch's threads spinning against it for the same cores made re-runs many times slower (docs/benchmarks.md)."""

    def run(self) -> int:
        from ppg_core.run_files import check_run_dir

        try:
            check_run_dir(self.run_dir)  # before viser and torch load: bad input is said at once
        except ConfigError as error:
            fail(str(error))
        from .viser.open_run import RunBrowser

        warn_if_public(self.serve.host)
        use_torch_threads(self.torch_threads)
        browser = RunBrowser(self.run_dir, host=self.serve.host, port=self.port)
        announce(
            f"run {self.run_dir}", browser.url, open_browser=self.serve.open, moved=moved_port(self.port, browser.port)
        )
        return serve_until_done([browser], self.serve.serve_secs)


@dataclass(frozen=True)
class DemoCommand:
    """The guided lessons of the clipping quadrants on a real AntBulletEnv-v0 batch: no training needed."""

    list: bool = False
    """Name the lessons and exit."""
    lesson: str | None = None
    """Start at this lesson (a key from --list)."""
    serve: tyro.conf.OmitArgPrefixes[ServeOptions] = dataclasses.field(default_factory=ServeOptions)
    port: int = 8090
    """The page's port (the next free one above it if taken)."""
    torch_threads: int = 1
    """Threads torch uses for the page's re-runs. One: the browser that draws the page shares the machine, and
    torch's threads spinning against it for the same cores made re-runs many times slower (docs/benchmarks.md)."""

    def run(self) -> int:
        from .lessons import lesson_by_key, lesson_list, load_demo_batch

        if self.list:
            print(lesson_list())
            return EXIT_OK
        if self.lesson is not None:
            try:
                lesson_by_key(self.lesson)
            except KeyError as error:
                fail(f"--lesson: {error.args[0]} (see ppg-viz demo --list)")
        use_torch_threads(self.torch_threads)
        try:
            batch = load_demo_batch()
        except ConfigError as error:
            fail(f"{error} (regenerate it with: python -m ppg_viz.lessons.make_demo_batch)")
        from .lessons.page import DemoRoom

        warn_if_public(self.serve.host)
        room = DemoRoom(batch, host=self.serve.host, port=self.port, lesson=self.lesson)
        announce("lessons", room.url, open_browser=self.serve.open, moved=moved_port(self.port, room.port))
        return serve_until_done([room], self.serve.serve_secs)


def _resume_dir(args: Sequence[str]) -> Path | None:
    for index, arg in enumerate(args):
        if arg == "--resume" and index + 1 < len(args):
            return Path(args[index + 1])
        if arg.startswith("--resume="):
            return Path(arg.split("=", 1)[1])
    return None


def resumed_default(resume: Path) -> TrainCommand:
    """``train --resume DIR``: the folder's config is the default, so only flags given differ from it."""
    if not resume.is_dir():
        fail(f"--resume {resume}: no such run folder; pass the folder of an earlier ppg-viz train run")
    try:
        saved = RunFiles.read_config(resume)
    except ConfigError as error:
        fail(str(error))
    return TrainCommand(config=dataclasses.replace(saved, resume=resume, out=resume))


def check_resume(command: TrainCommand, saved: TrainConfig, resume: Path) -> None:
    """A resumed run keeps its env, algorithm, number of envs and folder."""
    for name in ("env", "algo", "num_envs"):
        given, saved_value = getattr(command.config, name), getattr(saved, name)
        if given != saved_value:
            flag = f"--{name.replace('_', '-')}"
            fail(
                f"--resume {resume} is a run of {flag} {saved_value}, not {given}: drop {flag} to continue it, or start a new run with --out"
            )
    if command.config.out is not None and command.config.out != resume:
        fail(f"--out {command.config.out} and --resume {resume} differ: a resumed run stays in its folder; drop --out")


Command = TrainCommand | ReplayCommand | OpenCommand | DemoCommand | GridCommand | EvalCommand | ReportCommand


def parse(args: Sequence[str]) -> Command:
    """The command line as one of the commands (tyro's subcommands)."""
    if args and not args[0].startswith("-") and args[0] not in COMMANDS:
        fail(f"unknown command {args[0]!r}: use one of {', '.join(COMMANDS)}")
    resume = _resume_dir(args) if args and args[0] == "train" else None
    train_default = resumed_default(resume) if resume is not None else tyro.MISSING_NONPROP
    commands = (
        Annotated[TrainCommand, tyro.conf.subcommand("train", default=train_default)]
        | Annotated[ReplayCommand, tyro.conf.subcommand("replay")]
        | Annotated[OpenCommand, tyro.conf.subcommand("open")]
        | Annotated[DemoCommand, tyro.conf.subcommand("demo")]
        | Annotated[GridCommand, tyro.conf.subcommand("grid")]
        | Annotated[EvalCommand, tyro.conf.subcommand("eval")]
        | Annotated[ReportCommand, tyro.conf.subcommand("report")]
    )
    command = tyro.cli(commands, args=list(args), prog="ppg-viz")  # type: ignore[call-overload]
    if resume is not None and isinstance(train_default, TrainCommand) and isinstance(command, TrainCommand):
        check_resume(command, train_default.config, resume)
    return command


def main(argv: Sequence[str] | None = None) -> int:
    command = parse(list(sys.argv[1:] if argv is None else argv))
    try:
        return command.run()
    except ServeError as error:
        fail(str(error))


if __name__ == "__main__":
    raise SystemExit(main())
