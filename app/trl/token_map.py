"""The completions of a snapshot, token by token, coloured by class: which tokens TRL's clip stopped.

The plane shows where each token lies; this view shows where it sits in its completion. Each of
a snapshot's first :data:`MAX_COMPLETIONS` completions is a header line (its number, reward,
advantage and group) above its tokens, read left to right in lines of :data:`LINE_TOKENS`; each
drawn token a disc coloured by its class (the plane's colours, the class's name on hover) and
labelled with its text. A
subsampled snapshot shows the tokens drawn (the row's label says how many of its tokens those
are). At sequence level (GSPO, RLOO) a completion has one class: its tokens are not points, and
the view says so.

Kept like the plane's clouds: for the generation batches the recording keeps clouds of
(:class:`~ppg_viz.rerun.recorder.PlaneBudget`); elsewhere the view says which batches it keeps.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np
import rerun as rr

from ppg_core.plane import PointClass
from ppg_core.settings import KeepSchedule

from ..palette import CLASS_COLOURS
from ..rerun.blueprint import TOKEN_LINE
from ..rerun.streams import Stream
from .snapshot import TokenSnapshot

ROOT: Final = "completions"
"""The view's entities: ``completions/tokens``, ``completions/rows`` and ``completions/note``."""
MAX_COMPLETIONS: Final = 16
"""Completions per snapshot: its first (by completion number) among the points drawn."""
LEGEND: Final = "pale: clipped by TRL's rule (hover a token for its class)"
"""The view's first line."""
LINE_TOKENS: Final = TOKEN_LINE
"""Tokens per line (the layout's, :data:`~ppg_viz.rerun.blueprint.TOKEN_LINE`)."""


@dataclass(frozen=True)
class TokenMap:
    """The discs and completion headers of one snapshot's completions (:func:`token_map`)."""

    centers: np.ndarray
    """``[N, 2]`` (column + 0.5, line + 0.5): along a line of :data:`LINE_TOKENS`, then down."""
    class_ids: np.ndarray
    """``[N]`` uint8 :class:`~ppg_core.plane.PointClass` ids."""
    texts: np.ndarray
    """``[N]`` the tokens' texts."""
    header_centers: np.ndarray
    """``[R, 2]`` each completion's header line, above its tokens."""
    headers: list[str]


def token_map(snapshot: TokenSnapshot, max_completions: int = MAX_COMPLETIONS) -> TokenMap | None:
    """The snapshot's first ``max_completions`` completions, each a header line and its tokens in
    lines of :data:`LINE_TOKENS`; None at sequence level (a point is a completion there) or without points."""
    if snapshot.level != "token" or not len(snapshot.completion_index):
        return None
    completions = np.unique(snapshot.completion_index)[:max_completions]
    keep = np.isin(snapshot.completion_index, completions)
    completion_of, position = snapshot.completion_index[keep], snapshot.position_in_completion[keep].astype(np.int64)
    top, headers, header_lines = {}, [], []
    line = 1  # line 0: the legend
    for completion in completions:
        mine = snapshot.completion_index == completion
        first = int(np.argmax(mine))
        drawn, length = int(mine.sum()), int(snapshot.completion_length[first])
        tokens = (
            f"{length} token{'s' if length != 1 else ''}" if drawn == length else f"{drawn} of {length} tokens drawn"
        )
        headers.append(
            f"#{int(completion)}  reward {float(snapshot.reward[first]):.3g}  A {float(snapshot.advantages[first]):+.3f}"
            f"  group {int(snapshot.group_index[first])}  {tokens}"
        )
        header_lines.append(line)
        top[int(completion)] = line + 1
        line += 1 + max(1, -(-length // LINE_TOKENS))
    lines = np.array([top[int(c)] for c in completion_of], dtype=np.int64) + position // LINE_TOKENS
    columns = position % LINE_TOKENS
    return TokenMap(
        centers=np.stack([columns + 0.5, lines + 0.5], axis=1).astype(np.float32),
        class_ids=snapshot.class_ids[keep].astype(np.uint8),
        texts=np.asarray(snapshot.token_text[keep], dtype=str),
        header_centers=np.array([[LINE_TOKENS / 2, line + 0.5] for line in header_lines], dtype=np.float32),
        headers=headers,
    )


def log_token_map_frame(stream: Stream) -> None:
    """The class names and colours of the view (static), as the plane's."""
    annotation = [
        rr.ClassDescription(info=rr.AnnotationInfo(id=class_id, label=name, color=CLASS_COLOURS[class_id]))
        for class_id, name in PointClass.NAMES.items()
    ]
    stream.log(ROOT, rr.AnnotationContext(annotation), static=True)


def log_token_map(stream: Stream, snapshot: TokenSnapshot) -> None:
    """One snapshot's completions at the stream's current time (the snapshot's)."""
    drawn = token_map(snapshot)
    if drawn is None:
        _say(
            stream,
            "a point is a completion at sequence level: its tokens share its class"
            if snapshot.level == "sequence"
            else "no tokens",
        )
        return
    stream.log(
        f"{ROOT}/tokens",
        rr.Points2D(drawn.centers, radii=0.42, class_ids=drawn.class_ids, labels=drawn.texts, show_labels=True),
    )
    centers = np.concatenate([[[LINE_TOKENS / 2, 0.5]], drawn.header_centers]).astype(np.float32)
    labels = [LEGEND, *drawn.headers]
    stream.log(f"{ROOT}/rows", rr.Points2D(centers, radii=0.01, labels=labels, show_labels=True))
    stream.log(f"{ROOT}/note", rr.Clear(recursive=False))


def log_not_kept(stream: Stream, generation: int, schedule: KeepSchedule) -> None:
    """At a generation batch whose tokens the recording does not keep: the view says so, not the last kept map."""
    _say(
        stream,
        f"generation {generation}: run.rrd keeps the tokens of batches {schedule.describe()}",
    )


def _say(stream: Stream, words: str) -> None:
    stream.log(f"{ROOT}/tokens", rr.Clear(recursive=False))
    stream.log(f"{ROOT}/rows", rr.Clear(recursive=False))
    note_at = [[LINE_TOKENS / 2, 0.5]]  # a label is centred on its point: the view's middle
    stream.log(f"{ROOT}/note", rr.Points2D(note_at, radii=0.01, labels=[words], show_labels=True))
