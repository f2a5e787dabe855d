"""The ``ppg-viz`` command: ``train`` (and, with the next issues, ``replay``, ``demo``, ``open``).

Bad input gets one line on stderr naming the problem and the fix, and exit code 2; nothing
is written before every check has passed.
"""

from __future__ import annotations

import dataclasses
import signal
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import NoReturn

import tyro

from ppg_core.config import ConfigError, TrainConfig
from ppg_core.envs import EnvError, check_env_id
from ppg_core.run_files import RunFiles, default_run_dir

EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130


@dataclass(frozen=True)
class TrainCommand:
    """Train VPG, PPO, PPG or PPG-NCLIP and watch the advantage-policy plane."""

    config: tyro.conf.OmitArgPrefixes[TrainConfig]
    viewer: bool = True
    """Serve the live browser view (--no-viewer for a headless run). The rerun view comes with the next release."""
    open: bool = True
    """Open a browser on the view when the machine has one (--no-open not to)."""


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
        default = TrainCommand(config=dataclasses.replace(saved, resume=resume, out=resume))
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

    from app.progress import TerminalProgress
    from ppg_core.control import Control
    from ppg_core.trainer import Trainer

    control = Control()
    observers = [TerminalProgress()]
    try:
        trainer = Trainer(config, run_dir=run_dir, observers=observers, control=control, resume=resume)
    except ConfigError as error:
        fail(str(error))

    def stop_on_signal(signum: int, frame: FrameType | None) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, stop_on_signal)
    try:
        result = trainer.run()
    except KeyboardInterrupt:
        print(
            f"\ninterrupted: checkpoints/last.pt keeps epoch {trainer.epoch - 1}; "
            f"continue with: ppg-viz train --resume {run_dir}",
            file=sys.stderr,
        )
        return EXIT_INTERRUPTED
    if result.status == "non_finite":
        fail(
            f"stopped at epoch {result.epochs_done}: {result.reason}; the last good checkpoint is {run_dir}/checkpoints/last.pt "
            "(lower --pi-lr or check the env's observations and rewards)"
        )
    print(f"done: {result.epochs_done} epochs in {run_dir} (progress.csv, checkpoints/)")
    return 0


COMMANDS = {"train": train}


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help"):
        print(
            "usage: ppg-viz {train} [--help] ...\n\n  train   train VPG, PPO or PPG and watch the advantage-policy plane"
        )
        return 0 if args else EXIT_BAD_INPUT
    name, rest = args[0], args[1:]
    if name not in COMMANDS:
        fail(f"unknown command {name!r}: use one of {', '.join(COMMANDS)}")
    return COMMANDS[name](rest)


if __name__ == "__main__":
    raise SystemExit(main())
