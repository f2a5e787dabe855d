"""A long run stays flat: the resident memory of every process ``ppg-viz train`` starts, sampled over 1M steps.

    python bench/soak.py                                  # the soak: 1M steps of HopperBulletEnv-v0
    python bench/soak.py --total-steps 20000 --sample-secs 5 --train-args="--robot-every 2"   # a smoke run

It runs ``ppg-viz train`` as a user would, with the live view (rerun's web viewer), the
control room (viser) and the robot render process on, and attaches one headless Chromium
tab to each page (the URLs the command prints). Every ``--sample-secs`` it walks the
trainer's process tree (``/proc/PID/task/*/children``) and reads each process's resident
memory (``VmRSS`` of ``/proc/PID/status``), naming each by its command line: the trainer,
its env workers and the robot render process (multiprocessing "spawn" children, told apart
by the render process's lowest CPU priority, nice 19), the rerun server (the ``rerun``
console script and the native server under it). Chromium's processes are the browser's,
not ppg-viz's: their total is reported on its own line, and each sample sets their threads
to the lowest priority (run as root, Chromium raises its renderer above the trainer). A
last sample is taken when the final epoch's line appears, while the env workers still run.

The samples go to a CSV, one row per process per sample, written as they come and again at
the end with each process's final name (the render process lowers its priority only once
it runs). The summary gives each process's RSS at 10% of the run (the first sample at or
past 10% of the env steps) and at 100% (its last sample, normally the final epoch's) and
the growth, and checks the targets: the trainer and each env worker grow by at most
``--max-growth-percent``; the rerun server never exceeds the ``--server-memory-limit``
ppg-viz gave it (read from the server's own command line). Exit code 0: every target met;
1: a target missed or the run failed; 2: bad input. See docs/benchmarks.md for the
figures.
"""

from __future__ import annotations

import contextlib
import csv
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import tyro
from chromium import CHROMIUM_FLAGS
from playwright.sync_api import sync_playwright

RENDERER_NICE = 19
"""app/robot.py lowers its render process to this priority; the env workers keep the trainer's."""

BYSTANDER_NICE = 19
"""The priority Chromium's threads are given at every sample (the browser is a bystander here)."""

PAGE_SIZE_BYTES = os.sysconf("SC_PAGE_SIZE")
CSV_COLUMNS = ["wall_secs", "env_steps", "pid", "name", "rss_bytes"]


@dataclass(frozen=True)
class Options:
    env: str = "HopperBulletEnv-v0"
    total_steps: int = 1_000_000
    """Env steps of the run (a smoke run: --total-steps 20000)."""
    sample_secs: float = 30.0
    """Seconds between memory samples."""
    max_growth_percent: float = 10.0
    """The trainer and each env worker may grow by at most this much from 10% to 100% of the run."""
    out: Path = Path("/tmp/soak")
    """Folder for the run folder (run/) and the samples (samples.csv); the run folder must not exist yet."""
    train_args: str = ""
    """More flags for ppg-viz train, as one shell-quoted string: --train-args="--robot-every 2 --seed 1"."""
    port: int = 39876
    """rerun's gRPC port (ppg-viz takes the next free one if taken; away from the defaults and the tests' 19876 and 29876)."""
    web_port: int = 39090
    control_port: int = 38080
    chromium: str = "chromium"
    """The Chromium executable (Debian's; playwright install cannot download here)."""


@dataclass
class Sample:
    wall_secs: float
    env_steps: int
    pid: int
    name: str
    rss_bytes: int


@dataclass
class TrainOutput:
    """What the train command printed, read by a thread: the page URLs and the epoch lines."""

    urls: dict[str, str] = field(default_factory=dict)
    env_steps: int = 0
    steps_per_second: list[float] = field(default_factory=list)
    final_epoch_seen: threading.Event = field(default_factory=threading.Event)
    lines: list[str] = field(default_factory=list)


def read_train_output(stream: Iterable[str], output: TrainOutput, log_path: Path) -> None:
    """Keep the train command's output (in ``log_path`` too) and parse what the soak needs from it."""
    epoch_line = re.compile(r"^epoch\s+(\d+)/(\d+)\s+steps\s+([\d,]+).*?(\d+) steps/s")
    with log_path.open("w") as log:
        for line in stream:
            log.write(line)
            log.flush()
            output.lines.append(line.rstrip())
            for page in ("live view", "control room"):
                found = re.match(rf"^{page}: (http://\S+)", line)
                if found:
                    output.urls[page] = found.group(1)
            epoch = epoch_line.match(line)
            if epoch:
                output.env_steps = int(epoch.group(3).replace(",", ""))
                output.steps_per_second.append(float(epoch.group(4)))
                if epoch.group(1) == epoch.group(2):
                    output.final_epoch_seen.set()


def children(pid: int) -> list[int]:
    """The direct children of ``pid``, from every one of its threads (a thread's fork is listed under it)."""
    found: list[int] = []
    try:
        for task in Path(f"/proc/{pid}/task").iterdir():
            try:
                found += [int(child) for child in (task / "children").read_text().split()]
            except OSError:
                continue  # the thread ended meanwhile
    except OSError:
        return []
    return found


def descendants(pid: int) -> list[int]:
    """``pid`` and everything under it, parents first."""
    order, pending = [], [pid]
    while pending:
        current = pending.pop(0)
        order.append(current)
        pending += children(current)
    return order


def rss_bytes(pid: int) -> int | None:
    """Resident memory (VmRSS); None once the process is gone (or a zombie, which has none)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


def command_line(pid: int) -> list[str]:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0")[:-1]
    except OSError:
        return []


def nice_value(pid: int) -> int:
    """Field 19 of /proc/PID/stat (after the command name, which may hold spaces and parentheses)."""
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[16])
    except (OSError, IndexError, ValueError):
        return 0


def process_name(pid: int, root_pid: int) -> str:
    """A name for a process ppg-viz started, from its command line (and, for a spawn child, its priority:
    the render process lowers it only once it runs, so a young one reads as "env worker" until then)."""
    argv = command_line(pid)
    text = " ".join(argv)
    if pid == root_pid:
        return "trainer"
    if "--serve-web" in argv:
        # A shell leads the group (it ends the server with ppg-viz, app/rerun/viewer.py); the
        # console script is Python; the native server it starts has the same arguments.
        if argv and Path(argv[0]).name == "sh":
            return "rerun server (guard shell)"
        is_python = bool(argv) and "python" in Path(argv[0]).name
        return "rerun server (console script)" if is_python else "rerun server"
    if "multiprocessing.resource_tracker" in text:
        return "multiprocessing resource tracker"
    if "spawn_main" in text:
        if nice_value(pid) >= RENDERER_NICE:
            return "robot render process"
        return "env worker"
    return Path(argv[0]).name if argv else f"pid {pid}"


def memory_limit_bytes(argv: list[str]) -> int | None:
    """``--server-memory-limit`` of the rerun server's command line, as rerun reads it
    (re_format::parse_bytes: kB/MB/GB/TB are powers of 1000, KiB/MiB/GiB/TiB of 1024, N% of RAM)."""
    if "--server-memory-limit" not in argv:
        return None
    text = argv[argv.index("--server-memory-limit") + 1].replace(" ", "")
    if text.endswith("%"):
        return int(float(text[:-1]) / 100 * os.sysconf("SC_PHYS_PAGES") * PAGE_SIZE_BYTES)
    units = {"kB": 1e3, "MB": 1e6, "GB": 1e9, "TB": 1e12, "KiB": 2**10, "MiB": 2**20, "GiB": 2**30, "TiB": 2**40}
    for unit, scale in units.items():
        if text.endswith(unit):
            return int(float(text[: -len(unit)]) * scale)
    return int(text.removesuffix("B"))


def lower_priority(pid: int) -> None:
    """Every thread of ``pid`` to nice 19. Chromium run as root raises its renderer to nice -8,
    which a user's browser cannot do; on 2 shared cores it would take the trainer's CPU."""
    try:
        threads = [int(task.name) for task in Path(f"/proc/{pid}/task").iterdir()]
    except OSError:
        return
    for thread in threads:
        with contextlib.suppress(OSError):
            os.setpriority(os.PRIO_PROCESS, thread, BYSTANDER_NICE)


def growth_percent(early_bytes: int, late_bytes: int) -> float:
    """Growth of resident memory from ``early_bytes`` to ``late_bytes``, in percent of the early value."""
    return 100.0 * (late_bytes - early_bytes) / early_bytes


def megabytes(value: int) -> str:
    return f"{value / 1e6:8.1f} MB"


def summarize(samples: list[Sample], options: Options, limit_bytes: int | None, browser_bytes: list[int]) -> bool:
    """Print the table (RSS at 10% and 100% per process, growth, the targets); True when every target is met."""
    early_steps = 0.1 * options.total_steps
    by_process: dict[tuple[str, int], list[Sample]] = {}
    for sample in samples:
        by_process.setdefault((sample.name, sample.pid), []).append(sample)
    print(f"\n{'process':34} {'pid':>7} {'RSS at 10%':>12} {'RSS at 100%':>12} {'growth':>8}  {'peak':>11}  target")
    all_met = True
    server_peak = 0
    for (name, pid), rows in sorted(by_process.items()):
        early = next((row for row in rows if row.env_steps >= early_steps), None)
        late, peak = rows[-1], max(row.rss_bytes for row in rows)
        growth = growth_percent(early.rss_bytes, late.rss_bytes) if early is not None else float("nan")
        target = ""
        if name == "trainer" or name.startswith("env worker"):
            met = early is not None and growth <= options.max_growth_percent
            target = f"growth <= {options.max_growth_percent:g}%: {'met' if met else 'MISSED'}"
            all_met &= met
        if name.startswith("rerun server"):
            server_peak += peak
        early_text = megabytes(early.rss_bytes) if early is not None else f"{'-':>11}"
        late_at = 100 * late.env_steps / options.total_steps
        print(f"{name:34} {pid:>7} {early_text:>12} {megabytes(late.rss_bytes):>12} {growth:+7.1f}%  "
              f"{megabytes(peak)}  {target}  (last sample at {late_at:.0f}%)")  # fmt: skip
    if limit_bytes is None:
        print("rerun server: no --server-memory-limit on its command line (rerun's default is 1GiB): MISSED")
        all_met = False
    else:
        within = server_peak <= limit_bytes
        all_met &= within
        print(f"rerun server (console script + server) peak {megabytes(server_peak).strip()} against its "
              f"--server-memory-limit {megabytes(limit_bytes).strip()} ({100 * server_peak / limit_bytes:.1f}%): "
              f"{'met' if within else 'MISSED'}")  # fmt: skip
    if browser_bytes:
        print(f"Chromium (not ppg-viz's; two tabs, sum of its processes' RSS): {megabytes(browser_bytes[0]).strip()} "
              f"first, {megabytes(browser_bytes[-1]).strip()} last, {megabytes(max(browser_bytes)).strip()} peak")  # fmt: skip
    return all_met


def final_names(samples: list[Sample]) -> None:
    """Give every sample of a process the name of its last sample (a render process starts out looking
    like an env worker), and number the env workers in the order they started (by pid)."""
    last = {sample.pid: sample.name for sample in samples}
    workers = sorted(pid for pid, name in last.items() if name == "env worker")
    for pid in workers:
        last[pid] = f"env worker {workers.index(pid)}"
    for sample in samples:
        sample.name = last[sample.pid]


def write_samples(samples: list[Sample], path: Path) -> None:
    with path.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(CSV_COLUMNS)
        writer.writerows([f"{s.wall_secs:.1f}", s.env_steps, s.pid, s.name, s.rss_bytes] for s in samples)


def train_command(options: Options, run_dir: Path) -> list[str]:
    beside = Path(sys.executable).with_name("ppg-viz")
    ppg_viz = str(beside) if beside.exists() else "ppg-viz"
    return [ppg_viz, "train", "--env", options.env, "--total-steps", str(options.total_steps), "--out", str(run_dir),
            "--port", str(options.port), "--web-port", str(options.web_port), "--control-port",
            str(options.control_port), "--no-open", *shlex.split(options.train_args)]  # fmt: skip


def wait_for_urls(output: TrainOutput, process: subprocess.Popen[str], timeout_secs: float = 300.0) -> None:
    deadline = time.monotonic() + timeout_secs
    while len(output.urls) < 2:
        if process.poll() is not None:
            time.sleep(0.5)  # let the reader take the last lines
            tail = " | ".join(output.lines[-3:])
            print(f"soak: ppg-viz train exited (code {process.returncode}) before printing both URLs: {tail}",
                  file=sys.stderr)  # fmt: skip
            raise SystemExit(2 if process.returncode == 2 else 1)  # 2: it refused our flags
        if time.monotonic() > deadline:
            raise SystemExit(f"soak: ppg-viz train printed no live view and control room URL in {timeout_secs:.0f} s")
        time.sleep(0.2)


@dataclass
class Sampler:
    """Every sample taken so far, its CSV (written as it comes), the server's limit and the browser's totals."""

    csv_file: TextIO
    samples: list[Sample] = field(default_factory=list)
    browser_bytes: list[int] = field(default_factory=list)
    limit_bytes: int | None = None

    def sample(self, root_pid: int, env_steps: int, wall_secs: float) -> None:
        ours = descendants(root_pid)
        for pid in ours:
            rss = rss_bytes(pid)
            if rss is None:
                continue
            name = process_name(pid, root_pid)
            if name.startswith("rerun server") and self.limit_bytes is None:
                self.limit_bytes = memory_limit_bytes(command_line(pid))
            self.samples.append(Sample(wall_secs, env_steps, pid, name, rss))
            csv.writer(self.csv_file).writerow([f"{wall_secs:.1f}", env_steps, pid, name, rss])
        self.csv_file.flush()  # a run still going can be read (and one that dies keeps its samples)
        # Everything else under this process is Playwright's driver and the Chromium it started.
        chromium = [pid for pid in descendants(os.getpid())[1:] if pid not in ours and "chrom" in
                    " ".join(command_line(pid)[:1]).lower()]  # fmt: skip
        self.browser_bytes.append(sum(rss_bytes(pid) or 0 for pid in chromium))
        for pid in chromium:
            lower_priority(pid)
        trainer = next((s.rss_bytes for s in reversed(self.samples) if s.name == "trainer"), 0)
        print(f"soak: {wall_secs:7.0f} s  {env_steps:>9,} steps  trainer {megabytes(trainer).strip()}  "
              f"browser {megabytes(self.browser_bytes[-1]).strip()}", flush=True)  # fmt: skip


def watch(process: subprocess.Popen[str], output: TrainOutput, options: Options, executable: str, sampler: Sampler,
          started: float) -> None:  # fmt: skip
    """A Chromium tab on each page, and a sample every --sample-secs (and at the final epoch) until the run ends;
    ``started``: when the train command started (monotonic seconds), from which the samples' times count."""
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=executable, args=CHROMIUM_FLAGS)
        crashed: list[str] = []
        pages = []
        for page_name in ("live view", "control room"):
            page = browser.new_page(viewport={"width": 1600, "height": 1000})
            page.on("crash", lambda crashed_page: crashed.append(crashed_page.url))
            page.goto(output.urls[page_name])
            pages.append(page)
        print(f"soak: a Chromium tab on each of {output.urls}", flush=True)
        next_sample, final_taken = time.monotonic(), False
        while process.poll() is None:
            final_now = output.final_epoch_seen.is_set() and not final_taken
            if time.monotonic() >= next_sample or final_now:
                final_taken |= final_now
                next_sample = time.monotonic() + options.sample_secs
                sampler.sample(process.pid, output.env_steps, time.monotonic() - started)
            pages[0].wait_for_timeout(200)  # keeps Playwright's event loop turning
        if crashed:
            print(f"soak: a Chromium tab crashed during the run: {', '.join(crashed)}", flush=True)
        browser.close()


def main(options: Options) -> int:
    if options.total_steps <= 0 or options.sample_secs <= 0:
        print("soak: --total-steps and --sample-secs must be positive", file=sys.stderr)
        return 2
    executable = shutil.which(options.chromium)
    if executable is None:
        print(f"soak: {options.chromium} not found: apt-get install chromium", file=sys.stderr)
        return 2
    run_dir = options.out / "run"
    if run_dir.exists():
        print(f"soak: {run_dir} exists: give another --out or remove it", file=sys.stderr)
        return 2
    options.out.mkdir(parents=True, exist_ok=True)
    command = train_command(options, run_dir)
    print("soak: " + " ".join(command), flush=True)
    started = time.monotonic()
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)  # fmt: skip
    output = TrainOutput()
    reader = threading.Thread(target=read_train_output, args=(process.stdout, output, options.out / "train.log"), daemon=True)  # fmt: skip
    reader.start()
    try:
        wait_for_urls(output, process)
        with (options.out / "samples.csv").open("w", newline="") as handle:
            csv.writer(handle).writerow(CSV_COLUMNS)
            sampler = Sampler(handle)
            watch(process, output, options, executable, sampler, started)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGTERM)
            process.wait(60)
    reader.join(10)
    wall_secs = time.monotonic() - started
    rates = sorted(output.steps_per_second)
    median_rate = rates[len(rates) // 2] if rates else float("nan")
    print(f"\nsoak: ppg-viz train exited with code {process.returncode} after {wall_secs:.0f} s, {output.env_steps:,} env "
          f"steps, median epoch {median_rate:.0f} steps/s; samples in {options.out / 'samples.csv'}")  # fmt: skip
    final_names(sampler.samples)
    write_samples(sampler.samples, options.out / "samples.csv")
    met = summarize(sampler.samples, options, sampler.limit_bytes, sampler.browser_bytes)
    if process.returncode != 0 or output.env_steps < options.total_steps:
        print(f"soak: the run did not finish (exit code {process.returncode}): see {options.out / 'train.log'}")
        return 1
    print(f"soak: {'every target met' if met else 'a target was MISSED'}")
    return 0 if met else 1


if __name__ == "__main__":
    sys.exit(main(tyro.cli(Options)))
