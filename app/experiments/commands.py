"""``ppg-viz grid``, ``ppg-viz eval`` and ``ppg-viz report``: their flags and their entry functions.

Each function takes its parsed command and returns an exit code: 0 done, 1 some runs failed
(reported), 2 bad input (one line on stderr, nothing started, nothing overwritten), 130
interrupted (resumable). Bad input is checked in full before anything is written.
"""

from __future__ import annotations

import contextlib
import shlex
import signal
import sys
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING

import tyro

from ppg_core.config import ConfigError, TrainConfig, usable_cores

from ..exit_codes import EXIT_BAD_INPUT, EXIT_FAILED_RUNS, EXIT_INTERRUPTED
from ..serving import ServeError, ServeOptions, announce, interruptible, loopback_warning, wait_served
from .manifest import (
    GridInputError,
    GridSpec,
    Manifest,
    RunKey,
    load_manifest,
    parse_seeds,
    shared_train_fields,
)

if TYPE_CHECKING:
    from ..rerun.live import LiveView

BULLET_ENVS = ("AntBulletEnv-v0", "HalfCheetahBulletEnv-v0", "HopperBulletEnv-v0", "Walker2DBulletEnv-v0")


@dataclass(frozen=True)
class RunFlags(TrainConfig):
    """``train``'s flags that make sense for every run of a grid: TrainConfig's own fields (and
    docs), less the ones the grid sets per run (env, algo, seed, out, resume)."""

    env: tyro.conf.Suppress[str] = "AntBulletEnv-v0"
    algo: tyro.conf.Suppress[str] = "ppg"  # type: ignore[assignment]
    seed: tyro.conf.Suppress[int] = 10000
    out: tyro.conf.Suppress[Path | None] = None
    resume: tyro.conf.Suppress[Path | None] = None


@dataclass(frozen=True)
class GridCommand:
    """Train every (env, algo, seed) as one headless run on Ray, each an ordinary run folder under --out."""

    out: Path
    """The grid folder (GRID_DIR): grid.json, grid.log, runs/<env>/<algo>/s<seed>/. Re-running the same command resumes it.
    On a cluster it must be on storage every node sees, at the same path."""
    envs: tuple[str, ...] = BULLET_ENVS
    """Gymnasium env ids (default: the paper's four Bullet envs)."""
    algos: tuple[str, ...] = ("ppg", "ppo", "vpg")
    """Algorithms: ppg, ppo, vpg, ppg-nclip, ppo-nclip (PPG-NCLIP with --target-kl None gives Fig. 3's runaway)."""
    seeds: tuple[str, ...] = ("10000-10009",)
    """Seeds: integers and inclusive ranges, e.g. 10000-10009 or 10000 10003 (the paper's: 10000-10009)."""
    cpus_per_run: int | None = None
    """CPUs Ray reserves per run. Default: the cluster's CPUs / the runs to do, at least 1 and at most --num-envs.
    A run's roll-out and update alternate, each using its CPUs in turn, so one CPU per run with many runs keeps
    every core busy with one process each (no oversubscription); with fewer runs than cores each run gets the
    spare cores as env workers (--num-workers defaults to this). Torch keeps --torch-threads (1), so a run's
    results do not depend on the CPUs it was given."""
    address: str | None = None
    """HOST:PORT of a running Ray cluster's head to join (default: a local Ray on this machine). The grid checks
    first that every node sees --out (a probe file written and read back by a task on each node)."""
    viewer: bool = True
    """Serve one live rerun view of the whole grid while it runs (every run's return, entropy and KL, coloured by
    algo, and each run's latest plane; --no-viewer not to). GRID_DIR/grid.rrd holds the same view either way."""
    serve: tyro.conf.OmitArgPrefixes[ServeOptions] = field(default_factory=ServeOptions)
    port: int = 9876
    """The live view's rerun gRPC port (the next free one above it if taken)."""
    web_port: int = 9090
    """The live view's web page port (the next free one above it if taken)."""
    live_every_secs: float | None = None
    """The least seconds between the live view's updates (default: every 2 s look; GRID_DIR/grid.rrd gets every
    look). Each update makes an open page redraw, seconds of CPU where the browser draws in software (no GPU):
    30 halves what such a page costs."""
    train: tyro.conf.OmitArgPrefixes[RunFlags] = field(default_factory=RunFlags)

    def run(self) -> int:
        return grid(self)


def grid_spec(command: GridCommand) -> GridSpec:
    from ppg_core.envs import EnvError, check_env_id

    if not command.envs:
        raise GridInputError("--envs is empty: give at least one env id, e.g. --envs HopperBulletEnv-v0")
    if not command.algos:
        raise GridInputError("--algos is empty: give at least one of ppg, ppo, vpg, ppg-nclip, ppo-nclip")
    seeds = parse_seeds(command.seeds)
    for env in command.envs:
        try:
            check_env_id(env)
        except EnvError as error:
            raise GridInputError(f"--envs: {error}") from None
    if command.cpus_per_run is not None and command.cpus_per_run <= 0:
        raise GridInputError(f"--cpus-per-run must be positive, got {command.cpus_per_run}")
    for flag, port in (("--port", command.port), ("--web-port", command.web_port)):
        if not 0 < port < 65536:
            raise GridInputError(f"{flag} must be a TCP port, 1 to 65535, got {port}")
    if command.serve.serve_secs is not None and command.serve.serve_secs < 0:
        raise GridInputError(f"--serve-secs must be >= 0, got {command.serve.serve_secs:g}")
    if command.live_every_secs is not None and not command.live_every_secs >= 0:
        raise GridInputError(f"--live-every-secs must be >= 0, got {command.live_every_secs:g}")
    spec = GridSpec(tuple(command.envs), tuple(command.algos), seeds, shared_train_fields(command.train))
    for key in spec.run_keys():
        try:
            spec.config_for(key, key.run_dir(command.out), resume=False, execution={}).validate()
        except ConfigError as error:
            raise GridInputError(str(error)) from None
    return spec


def _existing_manifest(grid_dir: Path, spec: GridSpec) -> Manifest | None:
    """The folder's manifest if it is this grid's; None for a new folder; GridInputError otherwise."""
    if not grid_dir.exists():
        return None
    if not grid_dir.is_dir():
        raise GridInputError(f"--out {grid_dir} is a file: pick a folder")
    if not (grid_dir / "grid.json").is_file():
        if any(grid_dir.iterdir()):
            raise GridInputError(f"--out {grid_dir} exists, is not empty and is not a grid folder: pick a new folder")
        return None
    manifest = load_manifest(grid_dir, what="--out")
    saved, given = manifest.spec.to_dict(), spec.to_dict()
    # A grid.json from an older ppg-viz lacks the train flags added since: those runs had the
    # flag's default, so the same command still resumes them.
    defaults = shared_train_fields(TrainConfig())
    saved["train"] = {**{name: defaults[name] for name in given["train"] if name in defaults}, **saved["train"]}
    if saved != given:
        differences = [name for name in ("envs", "algos", "seeds") if saved[name] != given[name]]
        differences += [
            f"--{name.replace('_', '-')}" for name in given["train"] if saved["train"].get(name) != given["train"][name]
        ]
        raise GridInputError(
            f"--out {grid_dir} holds a different grid (it differs in {', '.join(differences)}): "
            "re-run its own command (see grid.json) or pick a new folder"
        )
    return manifest


def _raise_keyboard_interrupt(signum: int, frame: FrameType | None) -> None:
    raise KeyboardInterrupt


def grid(command: GridCommand) -> int:
    """``ppg-viz grid``: see :class:`GridCommand` and :mod:`ppg_viz.experiments.grid`."""
    from ..rerun.live import quiet_rerun_logs

    quiet_rerun_logs()  # before rerun's bindings load (grid_live loads them): they read RUST_LOG once
    import ray

    from .grid import ProgressPrinter, check_address, check_shared_storage, connect_ray, run_grid
    from .grid_live import GRID_RRD, LIVE_EVERY_SECS, GridView

    try:
        spec = grid_spec(command)
        manifest = _existing_manifest(command.out, spec)
        if command.address is not None:
            check_address(command.address)
        connect_ray(command.address)
    except GridInputError as error:
        return _bad_input("grid", error)
    live = None
    if command.viewer:
        try:
            live = _start_live_view(command)
        except ServeError as error:
            ray.shutdown()
            return _bad_input("grid", GridInputError(f"{error} (run the grid without it: --no-viewer)"))
    created = not command.out.exists()
    command.out.mkdir(parents=True, exist_ok=True)
    view, keep_serving = None, False
    try:
        if command.address is not None:
            try:
                check_shared_storage(command.out)
            except GridInputError as error:
                if created:
                    command.out.rmdir()
                return _bad_input("grid", error)
        if manifest is None:
            manifest = Manifest.new(spec)
        manifest.commands.append(shlex.join(["ppg-viz", *sys.argv[1:]]))
        todo = [key for key in spec.run_keys() if manifest.runs[key.name].state != "done"]
        cpus_per_run = command.cpus_per_run or default_cpus_per_run(
            int(ray.cluster_resources().get("CPU", usable_cores())), len(todo), command.train.num_envs
        )
        execution: dict[str, int | None] = {
            "num_workers": command.train.num_workers or min(cpus_per_run, command.train.num_envs),
            "torch_threads": command.train.torch_threads,
        }
        configs = {key: _run_config(spec, key, command.out, execution) for key in todo}
        print(
            f"grid {command.out}: {len(spec.run_keys()) - len(todo)} run(s) done, {len(todo)} to run, {cpus_per_run} CPU(s) each",
            flush=True,
        )
        every = LIVE_EVERY_SECS if command.live_every_secs is None else command.live_every_secs
        view = GridView(command.out, spec.run_keys(), live=live, live_every_secs=every)
        if live is not None:
            moved = (live.viewer.grpc_port, live.viewer.web_port) != (command.port, command.web_port)
            announce(
                "live view",
                live.viewer.url,
                open_browser=command.serve.open,
                moved=f"ports {command.port}/{command.web_port} were taken: using {live.viewer.grpc_port}/{live.viewer.web_port}"
                if moved
                else None,
            )
        signal.signal(signal.SIGTERM, _raise_keyboard_interrupt)
        try:
            all_done = run_grid(
                manifest, command.out, configs, cpus_per_run=cpus_per_run, say=ProgressPrinter(), watcher=view
            )
        except KeyboardInterrupt:
            print(
                f"\ninterrupted: re-run the same command to resume (grid.json in {command.out})",
                file=sys.stderr,
                flush=True,
            )
            return EXIT_INTERRUPTED
        keep_serving = True
    finally:
        if view is not None:
            view.close()
        ray.shutdown()
        if live is not None and not keep_serving:  # interrupted, bad input or an error: no view to keep
            live.stop()
    failed = [name for name, entry in manifest.runs.items() if entry.state == "failed"]
    print()
    for name in failed:
        print(f"failed: {name}: {manifest.runs[name].error}", file=sys.stderr)
    print(
        f"grid {command.out}: {len(spec.run_keys()) - len(failed)} done, {len(failed)} failed; next: ppg-viz eval {command.out}/runs/*/*/s*"
    )
    print(f"the grid's view: ppg-viz replay {command.out / GRID_RRD}", flush=True)
    if live is not None:
        _serve_after_grid(live, command.serve)
    return EXIT_FAILED_RUNS if failed or not all_done else 0


def _start_live_view(command: GridCommand) -> LiveView:
    """rerun's web viewer for the grid's live view, where ``--host``, ``--port`` and ``--web-port`` say."""
    from ..rerun.live import LiveView
    from ..rerun.viewer import RerunWebViewer
    from .grid_live import GRID_RRD

    warning = loopback_warning(command.serve.host)
    if warning:
        print(warning, file=sys.stderr)
    viewer = RerunWebViewer.start(host=command.serve.host, grpc_port=command.port, web_port=command.web_port)
    return LiveView(viewer, command.out / GRID_RRD)


def _serve_after_grid(live: LiveView, serve: ServeOptions) -> None:
    """Keep the view after the grid as ``train`` does (for ``--serve-secs``, or until Ctrl-C on a terminal), then stop it."""
    if (serve.serve_secs is not None or sys.stdin.isatty()) and live.serving():
        wait = f"for {serve.serve_secs:.0f} s" if serve.serve_secs is not None else "until Ctrl-C"
        print(f"grid done; the view stays at {live.viewer.url} {wait}", flush=True)
        with contextlib.suppress(KeyboardInterrupt), interruptible():
            wait_served(serve.serve_secs, live.serving)
    live.stop()


def default_cpus_per_run(cluster_cpus: int, runs_to_do: int, num_envs: int) -> int:
    """Fill the machine without oversubscribing it: cluster CPUs / runs, at least 1, at most num_envs
    (more CPUs than env workers would idle in the roll-out)."""
    return max(1, min(num_envs, cluster_cpus // max(1, runs_to_do)))


def _run_config(spec: GridSpec, key: RunKey, grid_dir: Path, execution: dict[str, int | None]) -> dict:
    return spec.config_for(key, key.run_dir(grid_dir), resume=False, execution=execution).to_dict()


def _bad_input(name: str, error: Exception) -> int:
    print(f"ppg-viz {name}: error: {error}", file=sys.stderr)
    return EXIT_BAD_INPUT


@dataclass(frozen=True)
class EvalCommand:
    """Evaluate trained models as Table 1 did (100 episodes each), with the stochastic policy and its mean action."""

    run_dirs: tyro.conf.Positional[tuple[Path, ...]]
    """Run folders (each with checkpoints/last.pt), e.g. GRID_DIR/runs/*/*/s*; they evaluate in parallel on Ray."""
    episodes: int = 100
    """Episodes per model and mode (the paper's: 100)."""
    seed: int = 0
    """Evaluation seed: episode k resets its env and draws its action noise from (seed, k)."""
    record: int = 0
    """Also write the first N episodes of each mode as robot frames into eval.rrd (0: none)."""
    address: str | None = None
    """HOST:PORT of a Ray cluster to evaluate on (default: a local Ray on this machine)."""

    def run(self) -> int:
        return evaluate(self)


def evaluate(command: EvalCommand) -> int:
    """``ppg-viz eval``: writes eval.csv and eval.json (and eval.rrd) beside each run."""
    from .eval import evaluate_many, load_policy

    try:
        if not command.run_dirs:
            raise GridInputError("give at least one run folder, e.g. ppg-viz eval GRID_DIR/runs/*/*/s*")
        if command.episodes <= 0:
            raise GridInputError(f"--episodes must be positive, got {command.episodes}")
        if command.record < 0:
            raise GridInputError(f"--record must be >= 0, got {command.record}")
        for run_dir in command.run_dirs:
            load_policy(run_dir)
        import ray  # after the run folders are checked: loading Ray takes seconds

        from .grid import check_address, connect_ray

        if command.address is not None:
            check_address(command.address)
        connect_ray(command.address)
    except GridInputError as error:
        return _bad_input("eval", error)
    try:
        summaries = evaluate_many(
            list(command.run_dirs), episodes=command.episodes, seed=command.seed, record=command.record
        )
    except KeyboardInterrupt:
        print("interrupted: the folders evaluated so far have their eval.json", file=sys.stderr)
        return EXIT_INTERRUPTED
    finally:
        ray.shutdown()
    for summary in summaries:
        stochastic, mean = summary["stochastic"], summary["mean"]
        print(
            f"{summary['run_dir']}: return {stochastic['return_mean']:.1f} +/- {stochastic['return_std']:.1f} "
            f"(mean action {mean['return_mean']:.1f} +/- {mean['return_std']:.1f}), entropy {summary['entropy']:.3f}"
        )
    return 0


@dataclass(frozen=True)
class ReportCommand:
    """Write GRID_DIR/report/: Table 1 beside the paper's, IQM with 95% CIs, Figures 3-6, grid.rrd and report.md."""

    grid_dir: tyro.conf.Positional[Path]
    """The folder a ppg-viz grid wrote (with grid.json); its evaluated runs fill the table."""

    def run(self) -> int:
        return report(self)


def report(command: ReportCommand) -> int:
    """``ppg-viz report``: a grid still running or partly failed reports what is there and names what is missing."""
    try:
        manifest = load_manifest(command.grid_dir, what="report")
    except GridInputError as error:
        return _bad_input("report", error)
    from .report import write_report  # matplotlib and the statistics: after the checks of bad input
    path = write_report(command.grid_dir, manifest)
    print(f"report: {path} (table1.md, table1.csv, figures, grid.rrd)")
    return 0
