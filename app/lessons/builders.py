"""The six lessons: each one's builder (bounds and iteration -> :class:`PlaneView`) and its text.

The texts are markdown files beside this module (``texts/<key>.md``: a ``# title`` line, then
the text), read when this module is imported; each cites the paper (Byun, Kim and Wang,
AAAI 2021): (2) L^VPG, (4) L^PPO, (5) L^PPG and L^PPG_NCLIP, Algorithm 1 the policy loop with
its KL early stop (lines 9-11). Figures are named as in this project: Fig. 1 the PPG iterations
on Ant, Fig. 2 the advantage-policy plane, Fig. 3 the VPG (= PPG-NCLIP) iterations
(docs/algorithms.md).
"""

from __future__ import annotations

from importlib import resources
from typing import Final

from ppg_core.algorithms import NO_CLIP, PPG_CLIP, PPO_CLIP
from ppg_core.plane import ppo_clip_lines

from .engine import DemoBatch, IterationRun
from .views import Lesson, PlaneView, ViewBuilder, clipped_masks, first_above, make_view, pick_iteration


def _ppg_run(demo: DemoBatch, upper: float, lower: float) -> IterationRun:
    """PPG's 80 iterations under the learner's bounds, without the early stop (as Fig. 1 shows them)."""
    return demo.run("ppg", upper=upper, lower=lower, target_kl=None)


def _quadrants(demo: DemoBatch, upper: float, lower: float, iteration: int | None) -> PlaneView:
    run = _ppg_run(demo, upper, lower)
    shown = pick_iteration("quadrants", iteration, 1, run.last_iteration, run.last_iteration)
    log_ratio = run.log_ratio[shown]
    counts = demo.counts(log_ratio, upper=upper, lower=lower)
    right = demo.advantages >= 0
    up, down = run.log_ratio > 0, run.log_ratio < 0
    curves = {
        "q1": (right & up).sum(axis=1),
        "q2": (~right & up).sum(axis=1),
        "q3": (~right & down).sum(axis=1),
        "q4": (right & down).sum(axis=1),
    }
    caption = (
        f"PPG iteration {shown}: Q1 {counts.q1} ({counts.ppg_clip_upper} clipped above u_b {upper:g}), "
        f"Q2 {counts.q2} (never clipped), Q3 {counts.q3} ({counts.ppg_clip_lower} clipped below l_b {lower:g}), "
        f"Q4 {counts.q4} (never clipped)"
    )
    return make_view(demo, log_ratio, PPG_CLIP, upper, lower, shown, (1, run.last_iteration), caption, curves=curves)


def _iteration_zero(demo: DemoBatch, upper: float, lower: float, iteration: int | None) -> PlaneView:
    run = _ppg_run(demo, upper, lower)
    shown = pick_iteration("iteration-0", iteration, 0, 0, 0)
    log_ratio = run.log_ratio[shown]
    counts = demo.counts(log_ratio, upper=upper, lower=lower)
    clipped = counts.ppg_clip_upper + counts.ppg_clip_lower
    stats = run.statistics[shown]
    caption = (
        f"iteration 0: {counts.axis} of {counts.total} samples on the axis (d = 0), {clipped} clipped; "
        f"objective {stats.objective:.4f}, k1 {stats.kl_k1:.4f}: the first step is a VPG step"
    )
    return make_view(demo, log_ratio, PPG_CLIP, upper, lower, shown, (0, 0), caption)


def _one_vpg_step(demo: DemoBatch, upper: float, lower: float, iteration: int | None) -> PlaneView:
    run = demo.run("vpg", upper=upper, lower=lower, target_kl=None, max_iterations=1)
    shown = pick_iteration("one-vpg-step", iteration, 1, 1, 1)
    log_ratio = run.log_ratio[shown]
    right = demo.advantages >= 0
    positive, negative = run.log_ratio[:, right].mean(axis=1), run.log_ratio[:, ~right].mean(axis=1)
    rose = float((log_ratio[right] > 0).mean())
    fell = float((log_ratio[~right] < 0).mean())
    counts = demo.counts(log_ratio, upper=upper, lower=lower)
    caption = (
        f"after 1 VPG step: A >= 0 mean d {positive[shown]:+.5f} ({rose:.0%} rose), "
        f"A < 0 mean d {negative[shown]:+.5f} ({fell:.0%} fell); k1 {run.statistics[shown].kl_k1:.5f}; "
        f"{counts.ppg_clip_upper + counts.ppg_clip_lower} beyond u_b/l_b"
    )
    # The lines are PPG's: at theta_old PPG's gradient is VPG's, so this is PPG's iteration 1 too.
    return make_view(
        demo,
        log_ratio,
        PPG_CLIP,
        upper,
        lower,
        shown,
        (1, 1),
        caption,
        curves={"mean_d_positive": positive, "mean_d_negative": negative},
    )


def _ppg_iterations(demo: DemoBatch, upper: float, lower: float, iteration: int | None) -> PlaneView:
    run = _ppg_run(demo, upper, lower)
    last = run.last_iteration
    shown = pick_iteration("ppg-iterations", iteration, 0, last, last)
    clipped = clipped_masks(
        demo.advantages, run.log_ratio, PPG_CLIP, upper=upper, lower=lower, clip_ratio=demo.clip_ratio
    )
    right = demo.advantages >= 0
    kl_k1 = run.kl_k1
    curves = {
        "clipped": clipped.sum(axis=1),
        "clipped_upper": (clipped & right).sum(axis=1),
        "clipped_lower": (clipped & ~right).sum(axis=1),
        "kl_k1": kl_k1,
        "objective": run.objective,
    }
    target = demo.settings.target_kl
    marks: dict[str, float] = {}
    stop_note = ""
    if target is not None:
        marks["target_kl"] = target
        # The run has no early stop; a run with one follows the same path until it fires.
        stop = first_above(kl_k1, target, before=last)
        if stop is not None:
            marks["early_stop_iteration"] = stop
        stop_note = (
            f"; the paper's stop (k1 > {target:g}) would end at iteration {stop}"
            if stop is not None
            else f"; k1 never exceeds the paper's target {target:g}"
        )
    caption = (
        f"PPG iteration {shown} of {last}: {curves['clipped'][shown]} samples clipped "
        f"({curves['clipped_upper'][shown]} above u_b, {curves['clipped_lower'][shown]} below l_b), "
        f"k1 {kl_k1[shown]:.4f}, objective {run.objective[shown]:.4f}{stop_note}"
    )
    return make_view(
        demo, run.log_ratio[shown], PPG_CLIP, upper, lower, shown, (0, last), caption, curves=curves, marks=marks
    )


def _ppo_vs_ppg(demo: DemoBatch, upper: float, lower: float, iteration: int | None) -> PlaneView:
    run = _ppg_run(demo, upper, lower)
    last = run.last_iteration
    shown = pick_iteration("ppo-vs-ppg", iteration, 0, last, last)
    options = {"upper": upper, "lower": lower, "clip_ratio": demo.clip_ratio}
    ppg = clipped_masks(demo.advantages, run.log_ratio, PPG_CLIP, **options)
    ppo = clipped_masks(demo.advantages, run.log_ratio, PPO_CLIP, **options)
    disagree_all = ppg ^ ppo
    disagree = disagree_all[shown].copy()
    disagree.flags.writeable = False
    only_ppo = int((ppo[shown] & ~ppg[shown]).sum())
    only_ppg = int((ppg[shown] & ~ppo[shown]).sum())
    ppo_upper, ppo_lower = ppo_clip_lines(demo.clip_ratio)
    caption = (
        f"PPG iteration {shown}: PPG clips {int(ppg[shown].sum())} (u_b {upper:g}, l_b {lower:g}), "
        f"PPO's rule would clip {int(ppo[shown].sum())} (d > {ppo_upper:.4f}, d < {ppo_lower:.4f}); "
        f"they disagree on {int(disagree.sum())}: {only_ppo} PPO only, {only_ppg} PPG only"
    )
    curves = {"ppg_clipped": ppg.sum(axis=1), "ppo_clipped": ppo.sum(axis=1), "disagree": disagree_all.sum(axis=1)}
    return make_view(
        demo,
        run.log_ratio[shown],
        PPG_CLIP,
        upper,
        lower,
        shown,
        (0, last),
        caption,
        faint_rule=PPO_CLIP,
        curves=curves,
        disagree=disagree,
    )


RUNAWAY_TARGET_KL: Final[float] = 0.015
"""The paper's D_MC^Target (Section "Algorithms and Settings")."""


def _runaway(demo: DemoBatch, upper: float, lower: float, iteration: int | None) -> PlaneView:
    free = demo.run("ppg-nclip", upper=upper, lower=lower, target_kl=None)
    stopped = demo.run("ppg-nclip", upper=upper, lower=lower, target_kl=RUNAWAY_TARGET_KL)
    last = free.last_iteration
    shown = pick_iteration("runaway", iteration, 0, last, last)
    log_ratio = free.log_ratio[shown]
    counts = demo.counts(log_ratio, upper=upper, lower=lower)
    free_k1, stopped_k1 = free.kl_k1, stopped.kl_k1
    marks = {"target_kl": RUNAWAY_TARGET_KL}
    if stopped.early_stopped:
        marks["early_stop_iteration"] = stopped.last_iteration
        stop_note = f"with target {RUNAWAY_TARGET_KL:g} it stops at iteration {stopped.last_iteration} (k1 {stopped_k1[-1]:.4f})"
    else:
        stop_note = f"with target {RUNAWAY_TARGET_KL:g} it never stops"
    caption = (
        f"PPG-NCLIP iteration {shown}: k1 {free_k1[shown]:.4g} without a target; {stop_note}; "
        f"{counts.ppg_clip_upper + counts.ppg_clip_lower} samples beyond u_b/l_b, where PPG would stop pushing"
    )
    curves = {"kl_k1_no_target": free_k1, "kl_k1_with_target": stopped_k1}
    return make_view(
        demo,
        log_ratio,
        NO_CLIP,
        upper,
        lower,
        shown,
        (0, last),
        caption,
        faint_rule=PPG_CLIP,
        curves=curves,
        marks=marks,
    )


BUILDERS: Final[dict[str, ViewBuilder]] = {
    "quadrants": _quadrants,
    "iteration-0": _iteration_zero,
    "one-vpg-step": _one_vpg_step,
    "ppg-iterations": _ppg_iterations,
    "ppo-vs-ppg": _ppo_vs_ppg,
    "runaway": _runaway,
}
"""The lessons in teaching order, by key (``--list``, ``--lesson``)."""


def read_text(key: str) -> tuple[str, str]:
    """``(title, text)`` of a lesson from ``texts/<key>.md``: the ``# title`` line, then the
    paragraphs, each one's lines joined by spaces (the files are wrapped for reading)."""
    source = (resources.files("ppg_viz.lessons") / "texts" / f"{key}.md").read_text(encoding="utf-8")
    heading, _, body = source.partition("\n")
    if not heading.startswith("# "):
        raise ValueError(f"texts/{key}.md must start with a '# title' line")
    paragraphs = [" ".join(part.split("\n")).strip() for part in body.strip().split("\n\n")]
    return heading[2:].strip(), "\n\n".join(paragraphs)


def _lessons() -> tuple[Lesson, ...]:
    return tuple(Lesson(key, *read_text(key), build=build) for key, build in BUILDERS.items())


LESSONS: Final[tuple[Lesson, ...]] = _lessons()


def lesson_by_key(key: str) -> Lesson:
    """The lesson with this key.

    Raises:
        KeyError: no such lesson; the message lists the keys.
    """
    for lesson in LESSONS:
        if lesson.key == key:
            return lesson
    raise KeyError(f"no lesson {key!r}; choose one of {', '.join(lesson.key for lesson in LESSONS)}")


def lesson_list() -> str:
    """One ``key: title`` line per lesson, in order (for ``--list``)."""
    return "\n".join(f"{lesson.key}: {lesson.title}" for lesson in LESSONS)
