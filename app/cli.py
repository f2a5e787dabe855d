"""The ``ppg-viz`` command: ``train`` (and, with the next issues, ``replay``, ``demo``, ``open``).

Bad input gets one line on stderr naming the problem and the fix, and exit code 2; nothing
is written before every check has passed.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import signal
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, NoReturn

import tyro

from ppg_core.allocator import keep_freed_memory
from ppg_core.config import ConfigError, TrainConfig
from ppg_core.envs import EnvError, check_env_id
from ppg_core.run_files import RunFiles, default_run_dir

if TYPE_CHECKING:
    from app.viewer import RerunWebViewer

EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130


@dataclass(frozen=True)
class ServeOptions:
    """Where the browser view is served."""

    host: str = "127.0.0.1"
    """Interface to bind. Anything but loopback lets anyone who can reach the port watch."""
    port: int = 9876
    """rerun's gRPC port (the next free one above it if taken)."""
    web_port: int = 9090
    """The web viewer page's port (the next free one above it if taken)."""
    open: bool = True
    """Open a browser on the view when the machine has one (--no-open not to)."""


@dataclass(frozen=True)
class TrainCommand:
    """Train VPG, PPO, PPG or PPG-NCLIP and watch the advantage-policy plane in a browser."""

    config: tyro.conf.OmitArgPrefixes[TrainConfig]
    serve: tyro.conf.OmitArgPrefixes[ServeOptions]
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


def exit_within(seconds: float, code: int) -> None:
    """Make sure the process ends ``seconds`` from now even if a clean-up step hangs: the run
    folder is complete after every epoch, so nothing is lost that a clean exit would keep."""

    def give_up() -> None:
        print(f"ppg-viz: clean-up took over {seconds:.0f} s; exiting", file=sys.stderr, flush=True)
        os._exit(code)

    timer = threading.Timer(seconds, give_up)
    timer.daemon = True
    timer.start()


def raise_keyboard_interrupt(signum: int, frame: FrameType | None) -> None:
    """SIGTERM (and, while training, Ctrl-C) end a command cleanly, keeping the last epoch;
    if the clean-up hangs, the process still exits within 30 s."""
    exit_within(30.0, EXIT_INTERRUPTED)
    raise KeyboardInterrupt


def start_viewer(serve: ServeOptions, *, files: list[Path] | None = None, hint: str = "") -> RerunWebViewer:
    """Start rerun's web viewer where ``serve`` says, saying so when it is not loopback."""
    from app.viewer import RerunWebViewer, ViewerError, loopback_warning

    warning = loopback_warning(serve.host)
    if warning:
        print(warning, file=sys.stderr)
    try:
        return RerunWebViewer.start(host=serve.host, grpc_port=serve.port, web_port=serve.web_port, files=files)
    except ViewerError as error:
        fail(f"{error}{hint}")


def announce_viewer(viewer: RerunWebViewer, serve: ServeOptions, what: str) -> None:
    """Print the page (and any port that moved), and open a browser unless told not to."""
    if (viewer.grpc_port, viewer.web_port) != (serve.port, serve.web_port):
        print(f"ports {serve.port}/{serve.web_port} were taken: using {viewer.grpc_port}/{viewer.web_port}")
    print(f"{what}: {viewer.url}", flush=True)
    if serve.open:
        viewer.open_browser()


def fail(message: str) -> NoReturn:
    print(f"ppg-viz: error: {message}", file=sys.stderr)
    raise SystemExit(EXIT_BAD_INPUT)


def _resume_dir(args: Sequence[str]) -> Path | None:
    for index, arg in enumerate(args):
        if arg == "--resume" and index + 1 < len(args):
            return Path(args[index + 1])
        if arg.startswith("--resume="):
            return Path(arg.split("=", 1)[1])
    return None


def parse_train(args: Sequence[str]) -> TrainCommand:
    """Parse ``train``'s flags. With ``--resume DIR`` the folder's config is the default, so
    only flags given on the command line differ from it."""
    resume = _resume_dir(args)
    default = None
    if resume is not None:
        if not resume.is_dir():
            fail(f"--resume {resume}: no such run folder; pass the folder of an earlier ppg-viz train run")
        try:
            saved = RunFiles.read_config(resume)
        except ConfigError as error:
            fail(str(error))
        default = TrainCommand(config=dataclasses.replace(saved, resume=resume, out=resume), serve=ServeOptions())
    command = tyro.cli(TrainCommand, args=list(args), default=default, prog="ppg-viz train")
    if resume is not None:
        saved_config = default.config if default is not None else command.config
        for name in ("env", "algo", "num_envs"):
            given, saved_value = getattr(command.config, name), getattr(saved_config, name)
            if given != saved_value:
                fail(
                    f"--resume {resume} is a run of --{name.replace('_', '-')} {saved_value}, not {given}: "
                    f"drop --{name.replace('_', '-')} to continue it, or start a new run with --out"
                )
        if command.config.out is not None and command.config.out != resume:
            fail(
                f"--out {command.config.out} and --resume {resume} differ: a resumed run stays in its folder; drop --out"
            )
    return command


def train(args: Sequence[str]) -> int:
    command = parse_train(args)
    config = command.config
    try:
        config.validate()
        check_env_id(config.env)
    except (ConfigError, EnvError) as error:
        fail(str(error))
    resume = config.resume is not None
    run_dir = config.resume if resume else (config.out or default_run_dir(config))
    assert run_dir is not None

    for name in ("plane_first_epochs", "plane_every"):
        if getattr(command, name) <= 0:
            fail(f"--{name.replace('_', '-')} must be positive, got {getattr(command, name)}")
    if command.plane_max_points is not None and command.plane_max_points <= 0:
        fail(f"--plane-max-points must be positive, got {command.plane_max_points}")

    from app.progress import TerminalProgress
    from app.recording import PlaneBudget, RerunRecorder
    from app.robot import RobotRenderer
    from ppg_core.control import Control
    from ppg_core.records import QueuedObserver
    from ppg_core.trainer import Trainer

    viewer = start_viewer(command.serve, hint=" (train without it: --no-viewer)") if command.viewer else None
    budget = PlaneBudget(command.plane_first_epochs, command.plane_every, command.plane_max_points)
    recorder = RerunRecorder(run_dir / "run.rrd", grpc_url=viewer.grpc_url if viewer else None, budget=budget)
    control = Control()
    observers: list = [TerminalProgress()]
    room = None
    if command.control_room:
        from app.control_room import ControlRoom

        room = ControlRoom(control, host=command.serve.host, port=command.control_port)
        observers.append(room)
    if command.robot and config.robot_every > 0:
        observers.append(
            RobotRenderer(
                recorder.log_frame,
                every_epochs=config.robot_every,
                frames=config.robot_frames,
                pose_sinks=[room.show_robot_clip] if room is not None else [],
            )
        )
    observers.append(QueuedObserver(recorder))
    try:
        trainer = Trainer(config, run_dir=run_dir, observers=observers, control=control, resume=resume)
    except ConfigError as error:
        if viewer:
            viewer.stop()
        if room:
            room.stop()
        fail(str(error))
    if viewer:
        announce_viewer(viewer, command.serve, "live view")
    if room:
        print(f"control room: {room.url}", flush=True)

    signal.signal(signal.SIGTERM, raise_keyboard_interrupt)
    signal.signal(signal.SIGINT, raise_keyboard_interrupt)
    try:
        result = trainer.run()
    except KeyboardInterrupt:
        print(
            f"\ninterrupted: checkpoints/last.pt keeps epoch {trainer.epoch - 1}; "
            f"continue with: ppg-viz train --resume {run_dir}",
            file=sys.stderr,
        )
        if viewer:
            viewer.stop()
        if room:
            room.stop()
        return EXIT_INTERRUPTED
    if viewer and sys.stdin.isatty() and result.status == "finished":
        print(f"training done; the view stays at {viewer.url} until Ctrl-C", flush=True)
        with contextlib.suppress(KeyboardInterrupt):
            while viewer.process.poll() is None:
                time.sleep(0.5)
    if viewer:
        viewer.stop()
    if room:
        room.stop()
    if result.status == "non_finite":
        fail(
            f"stopped at epoch {result.epochs_done}: {result.reason}; the last good checkpoint is {run_dir}/checkpoints/last.pt "
            "(lower --pi-lr or check the env's observations and rewards)"
        )
    print(
        f"done: {result.epochs_done} epochs in {run_dir} (run.rrd, progress.csv, checkpoints/); replay: ppg-viz replay {run_dir / 'run.rrd'}"
    )
    return 0


@dataclass(frozen=True)
class ReplayCommand:
    """Serve rerun's web viewer for saved runs: ppg-viz replay runs/A/run.rrd [runs/B/run.rrd ...]."""

    files: tyro.conf.Positional[tuple[Path, ...]]
    """One or more .rrd files (several open side by side, e.g. PPG against PPO)."""
    serve: tyro.conf.OmitArgPrefixes[ServeOptions]
    serve_secs: float | None = None
    """Stop after this many seconds (default: serve until Ctrl-C)."""


def replay(args: Sequence[str]) -> int:
    command = tyro.cli(ReplayCommand, args=list(args), prog="ppg-viz replay")
    from app.rrd import RrdError, check_rrd, readable_path

    if not command.files:
        fail("give at least one .rrd file: ppg-viz replay runs/<run>/run.rrd")
    paths = []
    for path in command.files:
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
    viewer = start_viewer(command.serve, files=paths)
    announce_viewer(viewer, command.serve, f"replaying {len(paths)} file(s)")
    signal.signal(signal.SIGTERM, raise_keyboard_interrupt)
    try:
        if command.serve_secs is not None:
            time.sleep(command.serve_secs)
        else:
            while viewer.process.poll() is None:
                time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        viewer.stop()
    return 0


@dataclass(frozen=True)
class OpenCommand:
    """Browse a run folder's epochs and re-run its kept epochs in the what-if lab: ppg-viz open runs/<run>."""

    run_dir: tyro.conf.Positional[Path]
    """The folder a ppg-viz train run wrote (config.json, progress.csv, run.rrd, batches/)."""
    host: str = "127.0.0.1"
    """Interface to bind. Anything but loopback lets anyone who can reach the port see the run."""
    port: int = 8080
    """The page's port (the next free one above it if taken)."""
    open: bool = True
    """Open a browser on the page when the machine has one (--no-open not to)."""
    serve_secs: float | None = None
    """Stop after this many seconds (default: serve until Ctrl-C)."""


def serve_until_done(serve_secs: float | None, stop) -> None:
    """Block until Ctrl-C, SIGTERM or ``serve_secs``, then call ``stop``."""
    signal.signal(signal.SIGTERM, raise_keyboard_interrupt)
    try:
        if serve_secs is not None:
            time.sleep(serve_secs)
        else:
            while True:
                time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        stop()


def announce_page(what: str, url: str, port: int, asked_port: int, open_browser: bool) -> None:
    if port != asked_port:
        print(f"port {asked_port} was taken: using {port}")
    print(f"{what}: {url}", flush=True)
    if open_browser:
        from app.viewer import open_in_browser

        open_in_browser(url)


def open_run(args: Sequence[str]) -> int:
    command = tyro.cli(OpenCommand, args=list(args), prog="ppg-viz open")
    from app.open_run import RunBrowser, check_run_dir
    from app.viewer import loopback_warning

    try:
        check_run_dir(command.run_dir)
    except ConfigError as error:
        fail(str(error))
    warning = loopback_warning(command.host)
    if warning:
        print(warning, file=sys.stderr)
    browser = RunBrowser(command.run_dir, host=command.host, port=command.port)
    announce_page(f"run {command.run_dir}", browser.url, browser.port, command.port, command.open)
    serve_until_done(command.serve_secs, browser.stop)
    return 0


@dataclass(frozen=True)
class DemoCommand:
    """The guided lessons of the clipping quadrants on a real AntBulletEnv-v0 batch: no training needed."""

    list: bool = False
    """Name the lessons and exit."""
    lesson: str | None = None
    """Start at this lesson (a key from --list)."""
    host: str = "127.0.0.1"
    """Interface to bind. Anything but loopback lets anyone who can reach the port see the page."""
    port: int = 8090
    """The page's port (the next free one above it if taken)."""
    open: bool = True
    """Open a browser on the page when the machine has one (--no-open not to)."""
    serve_secs: float | None = None
    """Stop after this many seconds (default: serve until Ctrl-C)."""


def demo(args: Sequence[str]) -> int:
    command = tyro.cli(DemoCommand, args=list(args), prog="ppg-viz demo")
    from app.lessons import lesson_by_key, lesson_list, load_demo_batch

    if command.list:
        print(lesson_list())
        return 0
    if command.lesson is not None:
        try:
            lesson_by_key(command.lesson)
        except KeyError as error:
            fail(f"--lesson: {error.args[0]} (see ppg-viz demo --list)")
    try:
        batch = load_demo_batch()
    except ConfigError as error:
        fail(f"{error} (regenerate it with: python -m app.make_demo_batch)")
    from app.demo import DemoRoom
    from app.viewer import loopback_warning

    warning = loopback_warning(command.host)
    if warning:
        print(warning, file=sys.stderr)
    room = DemoRoom(batch, host=command.host, port=command.port, lesson=command.lesson)
    announce_page("lessons", room.url, room.port, command.port, command.open)
    serve_until_done(command.serve_secs, room.stop)
    return 0


COMMANDS = {"train": train, "replay": replay, "open": open_run, "demo": demo}


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help"):
        print(
            "usage: ppg-viz {train,replay,open,demo} [--help] ...\n\n"
            "  train   train VPG, PPO or PPG and watch the advantage-policy plane\n"
            "  replay  serve rerun's view of saved run.rrd files\n"
            "  open    browse a run folder's epochs and re-run them in the what-if lab\n"
            "  demo    the guided lessons of the clipping quadrants (no training needed)"
        )
        return 0 if args else EXIT_BAD_INPUT
    name, rest = args[0], args[1:]
    if name not in COMMANDS:
        fail(f"unknown command {name!r}: use one of {', '.join(COMMANDS)}")
    keep_freed_memory()  # fewer page faults in every policy iteration (ppg_core/allocator.py)
    return COMMANDS[name](rest)


if __name__ == "__main__":
    raise SystemExit(main())
