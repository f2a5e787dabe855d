"""One :class:`~.snapshot.TokenSnapshot` from the tensors one ``_compute_loss`` call saw: the hook's heavy part.

The hook (:mod:`.hook`) wraps TRL's methods and keeps the generation batches' facts; what one
loss call read becomes a :class:`LossCall`, finished into a snapshot by :func:`finish`, in two
steps, each readable on its own: :func:`host_points` does the tensor work (TRL's rule, the
counts, the even subsample) on the tensors' device and makes the one copy off it;
:func:`snapshot_of` turns those host arrays, with the rows' generation facts, into the snapshot.

Where the loss's tensors are on the CPU and a micro-batch fits the budget, the call carries the
tensors themselves (:class:`LossTensors`, numpy) and :func:`finish` runs where the sink wants it:
the default sink's recording process (:mod:`.process`), off the training thread's interpreter.
Elsewhere (a GPU, a micro-batch over the budget) :func:`host_points` runs in the hook, on the
device. The same functions run either way, on the same values, so the snapshot is the same.
Nothing here wraps, stops or keeps anything: errors go up to the caller, which says them in one
line and lets training go on.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Final, Literal

import numpy as np
import torch

from ppg_core.plane import even_subsample
from ppg_core.records import frozen_array

from .rule import (
    ClipCounts,
    Level,
    TrlClipRule,
    class_entropy_sums,
    clip_flags,
    importance_log_weights,
    loss_mask,
    point_classes,
    rloo_log_ratio,
    token_log_ratio,
    trl_masked_means,
)
from .snapshot import ON_POLICY_MESSAGE, RLOO_ON_POLICY_MESSAGE, ROW_KEY, TokenSnapshot, TrlRunFacts


@dataclass(frozen=True)
class Generation:
    """What one generation batch holds for this process, by local row."""

    index: int
    reward: np.ndarray
    completion_index: np.ndarray
    group_index: np.ndarray


ROW_STRIDE: Final = 1 << 32
"""A row number (:data:`~.snapshot.ROW_KEY`) is ``generation * ROW_STRIDE + local row``."""


class PlaneWatchError(Exception):
    """Bad input for the hook: said in one line, and training goes on unrecorded."""


_HOST_DTYPES: Final = frozenset({torch.float16, torch.float32, torch.float64, torch.int32, torch.int64, torch.bool})
"""Tensor dtypes numpy holds as they are (bfloat16 has no numpy twin: such a call is reduced in the hook)."""


@dataclass(frozen=True)
class LossTensors:
    """What one ``_compute_loss`` call read, by name: torch tensors, or their numpy twins on the host.

    ``[B, T]`` per token (``per_token_logps``, ``entropies``, ``completion_ids``,
    ``completion_mask``, ``old_per_token_logps``, ``tool_mask``); ``advantages`` ``[B]`` or
    ``[B, T]``; ``old_logps`` ``[B]`` (RLOO); ``row_keys`` ``[B]`` (:data:`~.snapshot.ROW_KEY`).
    """

    per_token_logps: Any
    entropies: Any
    completion_ids: Any
    completion_mask: Any
    advantages: Any
    row_keys: Any
    old_per_token_logps: Any = None
    tool_mask: Any = None
    old_logps: Any = None

    @classmethod
    def of(cls, inputs: Mapping[str, Any], per_token_logps: torch.Tensor, entropies: torch.Tensor) -> LossTensors:
        """The tensors of the loss's ``inputs`` and of its ``_get_per_token_logps_and_entropies`` call."""
        return cls(
            per_token_logps=per_token_logps.detach(),
            entropies=entropies.detach(),
            completion_ids=inputs["completion_ids"],
            completion_mask=inputs["completion_mask"],
            advantages=inputs["advantages"],
            row_keys=inputs[ROW_KEY],
            old_per_token_logps=inputs.get("old_per_token_logps"),
            tool_mask=inputs.get("tool_mask"),
            old_logps=inputs.get("old_logps"),
        )

    def _fields(self) -> dict[str, Any]:
        return {field.name: getattr(self, field.name) for field in dataclasses.fields(self)}

    def on_host(self) -> LossTensors | None:
        """The numpy views of CPU tensors (no copy: pickling the call copies them), or None where a
        tensor is on another device or of a dtype numpy lacks: then the hook reduces on the device."""
        tensors = [value for value in self._fields().values() if value is not None]
        if any(value.device.type != "cpu" or value.dtype not in _HOST_DTYPES for value in tensors):
            return None
        return LossTensors(**{name: None if value is None else value.numpy() for name, value in self._fields().items()})

    def as_torch(self) -> LossTensors:
        """Torch tensors again (:func:`torch.from_numpy` of the host arrays; tensors stay as they are)."""
        return LossTensors(
            **{
                name: torch.from_numpy(value) if isinstance(value, np.ndarray) else value
                for name, value in self._fields().items()
            }
        )

    @property
    def slots(self) -> int:
        """``B * T``: at most this many points (tokens under the mask, or completions)."""
        return int(np.prod(self.completion_mask.shape))


@dataclass(frozen=True)
class HostPoints:
    """One ``_compute_loss`` call's points off the device (:func:`host_points`), from its one copy."""

    level: Level
    on_policy: bool
    """pi_old is pi_theta: d is 0 for every point (:data:`~.snapshot.ON_POLICY_MESSAGE`)."""
    total: int
    """Points before the subsample: tokens under the mask, or completions at sequence level."""
    stats: np.ndarray
    """``[8]`` float64 from :func:`~.rule.trl_masked_means`: the counts over every point, then TRL's means."""
    per_class: np.ndarray
    """``[3, 8]`` float64 from :func:`~.rule.class_entropy_sums`: points, tokens and entropy sums per class id."""
    arrays: np.ndarray
    """``[9, K]`` float64, one row per field of the kept points: A, d, entropy (rows 0-2), then class id,
    two-sided, token id, position, completion length and row key (rows 3-8, integers)."""
    completion_ids: np.ndarray
    """At sequence level the kept completions' token ids, flat (``K * T``, -1 where masked); empty at token level."""

    @property
    def row_keys(self) -> np.ndarray:
        """``[K]`` int64: each point's row key (:data:`~.snapshot.ROW_KEY`), for its completion's facts."""
        return self.arrays[8].astype(np.int64)


def host_points(
    tensors: LossTensors,
    *,
    kind: Literal["grpo", "rloo"],
    rule: TrlClipRule,
    max_points: int,
    rloo_on_policy: bool = False,
) -> HostPoints:
    """TRL's rule on the loss's own tensors, on their device, then the one copy off it.

    Every masked token (token level) or every completion (sequence level) is a point, in row-major
    order. The counts and the per-class sums cover every point; the point arrays are an even
    subsample of ``max_points``, drawn on the device, so a step of 10^6 tokens copies only those.

    Args:
        tensors: the call's tensors (:meth:`LossTensors.of`), torch tensors on their device.
        rloo_on_policy: RLOOTrainer's pi_old is pi_theta (its ``num_iterations`` and steps; the hook knows).
    """
    completion_ids, completion_mask = tensors.completion_ids, tensors.completion_mask
    advantages, per_token_logps, entropies = tensors.advantages, tensors.per_token_logps, tensors.entropies
    on_policy: bool
    if kind == "grpo":
        mask = loss_mask(completion_mask, tensors.tool_mask)
        if advantages.dim() == 1:
            advantages = advantages.unsqueeze(1)
        old = tensors.old_per_token_logps
        on_policy = old is None
        log_ratio = token_log_ratio(per_token_logps, old)
        log_weights = importance_log_weights(log_ratio, mask, rule.importance_sampling_level)
        level: Level = rule.importance_sampling_level
    else:
        mask = completion_mask
        log_weights = rloo_log_ratio(per_token_logps, completion_mask, tensors.old_logps)
        log_ratio = log_weights
        level = "sequence"
        on_policy = rloo_on_policy
    flags = clip_flags(advantages, log_weights, rule)
    classes = point_classes(advantages, log_weights, flags)
    stats = trl_masked_means(flags, mask if kind == "grpo" else None)
    # The points: every masked token (token level) or every completion (sequence level), row-major.
    weight = mask.bool()
    lengths = weight.sum(-1)
    width = completion_ids.shape[1]
    token_index = torch.nonzero(weight.reshape(-1)).squeeze(1)
    per_class = class_entropy_sums(classes, entropies, mask, token_index).reshape(-1)
    if level == "token":
        flat = token_index
    else:
        flat = torch.arange(completion_ids.shape[0], device=completion_ids.device) * width
    total = int(flat.numel())
    chosen = even_subsample(total, max_points)
    if chosen is not None:
        flat = flat[torch.from_numpy(chosen).to(flat.device)]
    rows, columns = flat // width, flat % width
    a = advantages.reshape(advantages.shape[0], -1)
    if level == "token":
        point_a = a.expand(-1, width).reshape(-1)[flat] if a.shape[1] == 1 else a.reshape(-1)[flat]
        point_d = log_ratio.reshape(-1)[flat]
        point_class = classes.reshape(-1)[flat]
        point_two_sided = flags.two_sided.reshape(-1)[flat]
        point_entropy = entropies.detach().reshape(-1)[flat]
        point_token = completion_ids.reshape(-1)[flat]
        point_position = columns
    else:
        point_a = a[:, 0][rows]
        point_d = log_weights.reshape(-1)[rows]
        point_class = classes.reshape(-1)[rows]
        point_two_sided = flags.two_sided.reshape(-1)[rows]
        token_entropy = (entropies.detach() * mask).sum(-1) / lengths.clamp(min=1)
        point_entropy = token_entropy[rows]
        point_token = torch.full_like(rows, -1)
        point_position = torch.full_like(rows, -1)
    row_keys = tensors.row_keys[rows]
    # Rows 0-2 float (A, d, entropy), rows 3-8 integer (class, two-sided, token, position, length, row key):
    # two stacks and two conversions, not nine.
    floats = torch.stack([point_a.float(), point_d.float(), point_entropy.float()])
    integers = torch.stack(
        [
            point_class.long(),
            point_two_sided.long(),
            point_token.long(),
            point_position.long(),
            lengths[rows].long(),
            row_keys.long(),
        ]
    )
    columns = floats.shape[0] + integers.shape[0]
    parts = [stats, per_class, floats.double().reshape(-1), integers.double().reshape(-1)]
    if level == "sequence":  # the completions' tokens, for their text (-1 where masked)
        parts.append(completion_ids[rows].masked_fill(~weight[rows], -1).double().reshape(-1))
    host = torch.cat(parts).cpu().numpy()  # the one copy off the device per snapshot
    n_stats, n_class, n_points = stats.numel(), per_class.numel(), columns * len(rows)
    return HostPoints(
        level=level,
        on_policy=on_policy,
        total=total,
        stats=host[:n_stats],
        per_class=host[n_stats : n_stats + n_class].reshape(3, -1),
        arrays=host[n_stats + n_class : n_stats + n_class + n_points].reshape(columns, -1),
        completion_ids=host[n_stats + n_class + n_points :],
    )


def tokenizer_of(trainer: Any) -> Any:
    """The trainer's tokenizer: its ``processing_class``, or a processor's ``tokenizer``; None without one."""
    processing = getattr(trainer, "processing_class", None)
    return getattr(processing, "tokenizer", processing)


class TokenTexts:
    """The tokens' texts by the run's tokenizer, each vocabulary id decoded once: a lookup table
    grown on demand, so a snapshot of 10^4 tokens costs a table lookup, not 10^4 decodes."""

    def __init__(self, tokenizer: Any) -> None:
        self.tokenizer = tokenizer
        """:func:`tokenizer_of` the trainer; None: a token's text is its id."""
        self._table: np.ndarray = np.empty(0, dtype=object)
        self._known: np.ndarray = np.zeros(0, dtype=bool)

    def decode(self, ids: list[int]) -> str:
        """A completion's text (its ids joined by spaces when the run has no tokenizer)."""
        tokenizer = self.tokenizer
        return str(tokenizer.decode(ids)) if tokenizer is not None else " ".join(map(str, ids))

    def tokens(self, ids: np.ndarray) -> np.ndarray:
        """``[K]`` the tokens' texts, each vocabulary id decoded once (a lookup table grown on demand)."""
        if not len(ids):
            return np.zeros(0, dtype=str)
        if int(ids.max()) >= len(self._table):
            size = int(ids.max()) + 1
            table, known = np.empty(size, dtype=object), np.zeros(size, dtype=bool)
            table[: len(self._table)], known[: len(self._known)] = self._table, self._known
            self._table, self._known = table, known
        missing = ids[~self._known[ids]]
        if len(missing):
            unique = np.unique(missing).tolist()
            tokenizer = self.tokenizer
            decoded = tokenizer.batch_decode([[i] for i in unique]) if tokenizer is not None else unique
            self._table[unique] = [str(text) for text in decoded]
            self._known[unique] = True
        return self._table[ids].astype(str)


@dataclass(frozen=True)
class LossCall:
    """One ``_compute_loss`` call as the hook hands it on, for :func:`finish` to make a snapshot of:
    its points (reduced on the device, or the loss's host tensors still to reduce) and what the
    hook knew when the call returned. Plain numpy and numbers: it pickles."""

    points: HostPoints | LossTensors
    generation: Generation | None
    """The generation batch the first row comes from (:func:`finish` checks that every row does)."""
    rloo_on_policy: bool
    step: int
    """The optimizer step the micro-batch's gradient goes into (``state.global_step + 1``)."""
    micro_step: int
    iteration: int
    latest_generation: int
    """The generation the snapshot names when it has no rows."""
    rank: int
    world_size: int
    trl_logged: Mapping[str, float]
    """TRL's own metric values appended by the same ``_compute_loss`` call."""


def finish(call: LossCall, facts: TrlRunFacts, texts: TokenTexts) -> TokenSnapshot:
    """The snapshot of one loss call of the run ``facts`` describes (its trainer kind, rule and
    budget): :func:`host_points` where the call carries host tensors, then :func:`snapshot_of` with
    its rows' generation facts (the same values wherever it runs)."""
    if isinstance(call.points, HostPoints):
        host = call.points
    else:
        host = host_points(
            call.points.as_torch(), kind=facts.kind, rule=facts.rule, max_points=facts.max_points,
            rloo_on_policy=call.rloo_on_policy,
        )  # fmt: skip
    keys = host.row_keys
    generation_index, local_rows = keys // ROW_STRIDE, keys % ROW_STRIDE
    generation = call.generation
    if len(keys) and (generation is None or np.any(generation_index != generation.index)):
        raise PlaneWatchError("the inputs' rows come from a generation batch the hook did not see")
    return snapshot_of(
        call, facts, host, generation=generation if len(keys) else None, local_rows=local_rows, texts=texts
    )


def snapshot_of(
    call: LossCall,
    facts: TrlRunFacts,
    host: HostPoints,
    *,
    generation: Generation | None,
    local_rows: np.ndarray,
    texts: TokenTexts,
) -> TokenSnapshot:
    """The snapshot a sink gets, from :func:`host_points`'s arrays and the rows' generation facts.

    Args:
        call: the loss call (its step, micro-step, iteration, TRL's logged values).
        facts: the run's (its trainer kind and rule).
        generation: the generation batch the rows come from (checked by :func:`finish`); None for no rows.
        local_rows: ``[K]`` each point's row in that batch.
        texts: the run's token texts, grown across snapshots.
    """
    arrays, level, per_class, rule = host.arrays, host.level, host.per_class, facts.rule
    kept = arrays.shape[1]
    token_ids = arrays[5].astype(np.int64)
    if level == "token":
        token_text = texts.tokens(token_ids)
    else:
        ids = host.completion_ids.astype(np.int64).reshape(kept, -1)
        token_text = np.array([texts.decode(row[row >= 0].tolist()) for row in ids], dtype=str)
    stats = host.stats
    counts = ClipCounts(
        points=int(stats[0]),
        low=int(stats[1]),
        high=int(stats[2]),
        region=int(stats[3]),
        two_sided=int(stats[4]),
        low_mean=float(stats[5]),
        high_mean=float(stats[6]),
        region_mean=float(stats[7]),
        metric_names=rule.metric_names,
    )
    empty = np.zeros(0, dtype=np.int64)
    return TokenSnapshot(
        step=call.step,
        micro_step=call.micro_step,
        iteration=call.iteration,
        generation=int(generation.index) if generation is not None else call.latest_generation,
        level=level,
        rule=rule,
        on_policy=host.on_policy,
        message=_message(facts.kind, host.on_policy, host.total, kept, level, call.world_size),
        rank=call.rank,
        world_size=call.world_size,
        total_points=host.total,
        advantages=frozen_array(arrays[0].astype(np.float32)),
        log_ratio=frozen_array(arrays[1].astype(np.float32)),
        class_ids=frozen_array(arrays[3].astype(np.uint8)),
        two_sided_clipped=frozen_array(arrays[4].astype(bool)),
        entropy=frozen_array(arrays[2].astype(np.float32)),
        token_id=frozen_array(token_ids),
        token_text=frozen_array(token_text if len(token_text) else np.zeros(0, dtype=str)),
        position_in_completion=frozen_array(arrays[6].astype(np.int32)),
        completion_length=frozen_array(arrays[7].astype(np.int32)),
        completion_index=frozen_array(generation.completion_index[local_rows] if generation else empty),
        group_index=frozen_array(generation.group_index[local_rows] if generation else empty),
        reward=frozen_array(generation.reward[local_rows] if generation else empty.astype(np.float32)),
        counts=counts,
        class_points={c: int(v) for c, v in enumerate(per_class[0]) if v > 0},
        class_tokens={c: int(v) for c, v in enumerate(per_class[1]) if v > 0},
        class_entropy={
            c: float(per_class[2][c] / per_class[1][c]) for c in range(per_class.shape[1]) if per_class[1][c] > 0
        },
        trl_logged=call.trl_logged,
    )


def _message(
    kind: Literal["grpo", "rloo"], on_policy: bool, total: int, kept: int, level: Level, world_size: int
) -> str:
    """The snapshot's words: the on-policy case, the subsample, rank-0 recording; "" when none applies."""
    parts = []
    if on_policy:
        parts.append(ON_POLICY_MESSAGE if kind == "grpo" else RLOO_ON_POLICY_MESSAGE)
    if kept < total:
        what = "tokens" if level == "token" else "completions"
        parts.append(f"{kept} of {total} {what} drawn (an even subsample; counts are over all {total})")
    if world_size > 1:
        parts.append(f"rank 0's tokens of {world_size} processes (TRL's logged clip ratios are over all)")
    return " ".join(parts)
