"""A run's entities besides its snapshots: what a stream is sent once (``run/config``, the
plane's frame, the series' styles, the clip lines), and what each epoch adds (``epoch/*``,
the replayed plane's label at an epoch whose cloud the file does not keep)."""

from __future__ import annotations

import math

import rerun as rr

from ppg_core.records import EpochRecord, MinibatchRolloutRecord, RolloutRecord, RunInfo, TokenRolloutRecord
from ppg_core.settings import KeepSchedule

from ..palette import CLIP_LINE, KL_COLOURS, OBJECTIVE_COLOURS
from ..plane_geometry import PlaneLines
from .plane import kept_elsewhere_label, label_points, log_clip, log_plane_frame
from .snapshots import set_snapshot_time
from .streams import Stream

SCHEMA_VERSION = 4
"""docs/recording.md's schema of run.rrd."""


def config_markdown(info: RunInfo) -> str:
    """``run/config``: what the run is (its producer, rule, points), its settings and its versions."""
    rows = "\n".join(f"| `{key}` | `{value}` |" for key, value in info.config.items())
    versions = "\n".join(f"| `{key}` | `{value}` |" for key, value in info.versions.items())
    producer = info.producer
    shape = ", ".join(
        f"{name} {value}"
        for name, value in (("obs dim", info.obs_dim), ("act dim", info.act_dim), ("epochs", info.total_epochs))
        if value is not None
    )
    return (
        f"# {info.title}\n\n"
        f"schema version: **{SCHEMA_VERSION}**{', ' + shape if shape else ''}\n\n"
        f"produced by **{producer.name}** {producer.version}, rule **{producer.clip_rule}**; one step: "
        f"{producer.iteration}; a snapshot's points: {producer.points_meaning}; advantages: "
        f"{producer.advantage_normalisation}\n\n"
        f"| hyperparameter | value |\n|---|---|\n{rows}\n\n"
        f"| package | version |\n|---|---|\n{versions}\n"
    )


def log_fixed_parts(recording: Stream, info: RunInfo, lines: PlaneLines) -> None:
    """What a run's stream is sent once: the config, the plane's static annotation and axes, the
    series' styles, and the clip lines in force."""
    recording.log("run/config", rr.TextDocument(config_markdown(info), media_type=rr.MediaType.MARKDOWN), static=True)
    log_plane_frame(recording)
    for name, colour in OBJECTIVE_COLOURS.items():
        recording.log(
            f"objective/{name}", rr.SeriesLines(colors=[colour], names=[f"L_{name}"], widths=[2.0]), static=True
        )
    for name, colour in KL_COLOURS.items():
        recording.log(f"kl/{name}", rr.SeriesLines(colors=[colour], names=[name], widths=[1.5]), static=True)
    recording.log("entropy", rr.SeriesLines(colors=[(120, 60, 160, 255)], names=["entropy"]), static=True)
    for name in ("mean", "min", "max"):
        recording.log(
            f"epoch/return/{name}",
            rr.SeriesLines(names=[f"return {name}"], widths=[2.0 if name == "mean" else 1.0]),
            static=True,
        )
    log_clip(recording, lines)


def log_kept_elsewhere(recording: rr.RecordingStream, record: RolloutRecord, update: int, kept: KeepSchedule) -> None:
    """The plane's label at an epoch whose cloud the file does not keep, from its first snapshot on."""
    set_snapshot_time(recording, update=update, epoch=record.epoch, iteration=0, env_steps=record.env_steps)
    recording.log("plane/label", rr.Points2D(**label_points([kept_elsewhere_label(record.epoch, kept)], CLIP_LINE)))


def epoch_scalars(record: RolloutRecord) -> dict[str, float]:
    """The ``epoch/*`` scalars of a roll-out: those its producer has (docs/recording.md)."""
    values: dict[str, float] = {"stop_iteration": record.stop_iteration}
    if isinstance(record, EpochRecord):
        values |= {
            "value_loss": record.value_loss_after,
            "explained_variance": record.explained_variance,
            "policy_std": record.policy_std,
            "steps_per_second": record.steps_per_second,
        }
    elif isinstance(record, MinibatchRolloutRecord):
        values["outside_band_fraction"] = record.outside_band_fraction
    elif isinstance(record, TokenRolloutRecord):
        values |= {"clipped_low_fraction": record.clipped_low_fraction, "clipped_high_fraction": record.clipped_high_fraction}
    returns = record.episode_returns
    if returns.size:
        values |= {"return/mean": returns.mean(), "return/min": returns.min(), "return/max": returns.max()}
        values["length"] = record.episode_lengths.mean()
    return {name: float(value) for name, value in values.items() if math.isfinite(value)}


def send_epoch_columns(
    streams: list[Stream], file: Stream, epochs: list[tuple[RolloutRecord, int]], kept: KeepSchedule
) -> None:
    """Several epochs' ``epoch/*`` scalars as columns (each at its last snapshot's update), and to
    the file the label of those whose cloud it keeps none of (at their first snapshot's)."""
    columns: dict[str, tuple[list[RolloutRecord], list[float]]] = {}
    for record, _ in epochs:
        for name, value in epoch_scalars(record).items():
            records, values = columns.setdefault(f"epoch/{name}", ([], []))
            records.append(record)
            values.append(value)
    for path, (records, values) in columns.items():
        times = epoch_times([(record, record.last_update) for record in records])
        for stream in streams:
            stream.send_columns(path, indexes=times, columns=rr.Scalars.columns(scalars=values))
    elsewhere = [(record, update) for record, update in epochs if not kept.keeps(record.epoch)]
    if elsewhere:
        texts = [kept_elsewhere_label(record.epoch, kept) for record, _ in elsewhere]
        file.send_columns("plane/label", indexes=epoch_times(elsewhere), columns=rr.Points2D.columns(**label_points(texts, CLIP_LINE)))


def epoch_times(epochs: list[tuple[RolloutRecord, int]]) -> list[rr.TimeColumn]:
    """The four timelines at each epoch's given update, iteration 0."""
    return [
        rr.TimeColumn("update", sequence=[update for _, update in epochs]),
        rr.TimeColumn("epoch", sequence=[record.epoch for record, _ in epochs]),
        rr.TimeColumn("iteration", sequence=[0] * len(epochs)),
        rr.TimeColumn("env_steps", sequence=[record.env_steps for record, _ in epochs]),
    ]
