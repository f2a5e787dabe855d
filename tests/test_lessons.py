"""The teaching lessons' claims, checked on the bundled AntBulletEnv-v0 batch they are shown on.

Each test pins something a lesson's text or caption says, computed independently of the
lesson engine where it can be (gradients by autograd through the paper's objectives, clip
sets from the raw coordinates), so a wrong lesson fails here rather than teaching it.

No test compares with a number computed on another machine: the batch's stored pi_old
log-probabilities are not read (every re-run evaluates theta_old here), and where two re-runs
are compared exactly, they are computed on this machine from the same tensors, so a CPU's
rounding applies to both alike. Counts are asserted as relations (more clipped under tighter
bounds, both rules clip only Q1 and Q3), never as one machine's figures.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ppg_core.algorithms import NO_CLIP, PPG_CLIP, PPO_CLIP, algorithm
from ppg_core.config import ConfigError
from ppg_core.plane import PointClass, plane_counts, ppo_clip_lines
from ppg_core.settings import Settings
from ppg_viz.lessons import (
    DEMO_BATCH_PATH,
    LESSON_ITERATIONS,
    LESSONS,
    DemoBatch,
    lesson_by_key,
    lesson_list,
    load_demo_batch,
)

PAPER_BOUNDS = {"upper": 0.2, "lower": -0.2}
TIGHT = {"upper": 0.05, "lower": -0.05}
LOOSE = {"upper": 0.3, "lower": -0.3}
TARGET_KL = 0.015
CLIPPED = (PointClass.Q1_CLIPPED, PointClass.Q3_CLIPPED)


@pytest.fixture(scope="module")
def demo():
    """One loaded batch for the whole file, so its re-runs are cached across tests; one torch
    thread, as the machine is shared (restored afterwards)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield load_demo_batch()
    torch.set_num_threads(threads)


def per_sample_gradient(algo: str, advantages: np.ndarray, log_ratio: np.ndarray, **bounds: float) -> np.ndarray:
    """d(sum of the objective's terms) / d(log pi) per sample, by autograd through the registry's objective.

    ``log pi`` is the leaf and ``log pi_old`` is zero, so ``d`` is exactly the snapshot's value.
    """
    logp = torch.tensor(log_ratio, dtype=torch.float32, requires_grad=True)
    terms = algorithm(algo).terms(logp, torch.zeros_like(logp), torch.tensor(advantages), Settings(**bounds))
    (gradient,) = torch.autograd.grad(terms.sum(), logp)
    return gradient.numpy()


# ---- the bundled batch -----------------------------------------------------------------------


def test_the_bundled_batch_is_a_real_ant_batch(demo: DemoBatch) -> None:
    assert DEMO_BATCH_PATH.is_file() and DEMO_BATCH_PATH.stat().st_size < 2 * 1024 * 1024
    assert demo.env == "AntBulletEnv-v0" and demo.act_dim == 8 and demo.obs_dim == 28
    state = demo.kept.state
    assert demo.samples == demo.advantages.shape[0] == state["observations"].shape[0] == state["actions"].shape[0]
    assert state["observations"].shape[1] == 28 and state["actions"].shape[1] == 8
    # A-hat: normalised over the roll-out to mean 0 and (population) std 1.
    assert abs(float(demo.advantages.mean())) < 1e-5
    assert abs(float(demo.advantages.std()) - 1.0) < 1e-4
    assert np.all(demo.advantages != 0), "no sample sits on A = 0, so every unclipped sample has a gradient"


def test_re_runs_leave_the_kept_epoch_as_loaded(demo: DemoBatch) -> None:
    """Every lesson re-runs from theta_old with the batch's own Adam state, whatever ran before."""
    for lesson in LESSONS:
        lesson.view(demo, **PAPER_BOUNDS)
    fresh = load_demo_batch()
    before, after = fresh.kept.state["policy_optimizer"]["state"], demo.kept.state["policy_optimizer"]["state"]
    for index, moments in before.items():
        for name, value in moments.items():
            assert torch.equal(value, after[index][name]), f"optimizer state {index}/{name} changed"
    again = DemoBatch(fresh.kept, fresh.path).run("ppg", **PAPER_BOUNDS, target_kl=None)
    assert np.array_equal(again.log_ratio, demo.run("ppg", **PAPER_BOUNDS, target_kl=None).log_ratio)


# ---- iteration 0 and one VPG step ------------------------------------------------------------


@pytest.mark.parametrize("bounds", [PAPER_BOUNDS, TIGHT])
def test_iteration_0_every_point_on_the_axis_nothing_clipped(demo: DemoBatch, bounds: dict[str, float]) -> None:
    view = lesson_by_key("iteration-0").view(demo, **bounds)
    assert view.iteration == 0 and view.iteration_range == (0, 0)
    assert np.all(view.log_ratio == 0.0)
    assert np.all(view.classes == PointClass.AXIS) and view.counts.axis == demo.samples
    assert view.counts.clipped(PPG_CLIP) == (0, 0) and view.counts.clipped(PPO_CLIP) == (0, 0)
    # The objective's gradient is the vanilla PG: A-hat for every sample (d L / d log pi, times N).
    gradient = per_sample_gradient("ppg", demo.advantages, view.log_ratio, **bounds)
    assert np.array_equal(gradient, demo.advantages)


def test_iteration_0_is_on_the_axis_whatever_machine_stored_the_batch(tmp_path) -> None:
    """The bundled batch was recorded on one CPU; another evaluates pi_old with other rounding.

    Its stored log pi_old, moved by one float32 ulp (as another CPU's kernels may round), must
    not move a single point off the axis: pi_old is evaluated by the re-run itself, by the same
    forward pass as iteration 0 (theta = theta_old, Algorithm 1 line 3).
    """
    state = torch.load(DEMO_BATCH_PATH, weights_only=True)
    stored = state["logp_old"].numpy()
    state["logp_old"] = torch.from_numpy(np.nextafter(stored, np.float32(np.inf)))
    assert np.all(state["logp_old"].numpy() != stored)
    path = tmp_path / "epoch_00002.pt"
    torch.save(state, path)
    perturbed = load_demo_batch(path)
    view = lesson_by_key("iteration-0").view(perturbed, **PAPER_BOUNDS)
    assert view.counts.axis == view.counts.total == perturbed.samples == 4000
    assert np.all(view.log_ratio == 0.0)


def test_ppg_s_first_step_is_the_vpg_step(demo: DemoBatch) -> None:
    vpg = demo.run("vpg", **PAPER_BOUNDS, target_kl=None, max_iterations=1)
    ppg = demo.run("ppg", **PAPER_BOUNDS, target_kl=None)
    assert np.array_equal(vpg.log_ratio[1], ppg.log_ratio[1])


def test_one_vpg_step_raises_good_actions_and_lowers_bad_ones_on_average(demo: DemoBatch) -> None:
    view = lesson_by_key("one-vpg-step").view(demo, **PAPER_BOUNDS)
    assert view.iteration == 1
    right = demo.advantages > 0
    assert view.log_ratio[right].mean() > 0
    assert view.log_ratio[~right].mean() < 0
    # ... while many points move the "wrong" way: the text's Q2 and Q4.
    assert view.counts.q2 > 0 and view.counts.q4 > 0


# ---- PPG iterations --------------------------------------------------------------------------


def test_clipped_samples_have_zero_gradient_and_only_they_do(demo: DemoBatch) -> None:
    lesson = lesson_by_key("ppg-iterations")
    first, last = lesson.view(demo, **PAPER_BOUNDS).iteration_range
    assert (first, last) == (0, LESSON_ITERATIONS)
    most_clipped = 0
    for iteration in range(first, last + 1):
        view = lesson.view(demo, **PAPER_BOUNDS, iteration=iteration)
        clipped = np.isin(view.classes, CLIPPED)
        gradient = per_sample_gradient("ppg", view.advantages, view.log_ratio, **PAPER_BOUNDS)
        assert np.all(gradient[clipped] == 0), f"a clipped sample has a gradient at iteration {iteration}"
        assert np.all(gradient[~clipped] != 0), f"an unclipped sample has no gradient at iteration {iteration}"
        # Q2 and Q4 by their coordinates, not by their class: never clipped.
        right, d = view.advantages >= 0, view.log_ratio
        assert np.all(gradient[(~right & (d > 0)) | (right & (d < 0))] != 0)
        assert int(clipped.sum()) == view.curves["clipped"][iteration] == sum(view.counts.clipped(PPG_CLIP))
        most_clipped = max(most_clipped, int(clipped.sum()))
    assert most_clipped > 0


def test_the_would_be_early_stop_is_where_the_paper_s_stop_fires(demo: DemoBatch) -> None:
    view = lesson_by_key("ppg-iterations").view(demo, **PAPER_BOUNDS)
    stopped = demo.run("ppg", **PAPER_BOUNDS, target_kl=TARGET_KL)
    if stopped.early_stopped:
        assert view.marks["early_stop_iteration"] == stopped.last_iteration
        assert f"would end at iteration {stopped.last_iteration}" in view.caption
    else:  # on this batch k1 may stay under the target for all 80 iterations
        assert "early_stop_iteration" not in view.marks and "never exceeds" in view.caption
        assert stopped.last_iteration == demo.settings.max_iterations
    assert np.array_equal(stopped.kl_k1, view.curves["kl_k1"][: stopped.last_iteration + 1])


def test_dragging_the_bounds_re_runs_and_recounts(demo: DemoBatch) -> None:
    lesson = lesson_by_key("ppg-iterations")
    tight = lesson.view(demo, **TIGHT, iteration=40)
    loose = lesson.view(demo, **LOOSE, iteration=40)
    assert not np.array_equal(tight.log_ratio, loose.log_ratio), "the iterations were re-run under the new bounds"
    assert not np.array_equal(tight.curves["objective"], loose.curves["objective"])
    # Recounted under each view's own bounds; on the same cloud, the tighter bounds clip more.
    for view, bounds in ((tight, TIGHT), (loose, LOOSE)):
        assert view.counts == plane_counts(view.advantages, view.log_ratio, **bounds, clip_ratio=0.2)
    tight_cloud_loose_bounds = plane_counts(tight.advantages, tight.log_ratio, **LOOSE, clip_ratio=0.2)
    assert tight.counts.ppg_clip_upper > tight_cloud_loose_bounds.ppg_clip_upper
    assert tight.counts.ppg_clip_lower > tight_cloud_loose_bounds.ppg_clip_lower


@pytest.mark.parametrize("lesson", LESSONS, ids=lambda lesson: lesson.key)
def test_every_lesson_counts_under_the_learner_s_bounds(demo: DemoBatch, lesson) -> None:
    for bounds in (TIGHT, LOOSE):
        view = lesson.view(demo, **bounds)
        assert (view.upper, view.lower) == (bounds["upper"], bounds["lower"])
        right, d = view.advantages >= 0, view.log_ratio
        assert view.counts.ppg_clip_upper == int((right & (d > bounds["upper"])).sum())
        assert view.counts.ppg_clip_lower == int((~right & (d < bounds["lower"])).sum())
        assert view.counts.total == demo.samples == view.classes.shape[0]
        if view.rule is PPG_CLIP:
            assert np.count_nonzero(view.classes == PointClass.Q1_CLIPPED) == view.counts.ppg_clip_upper
            assert np.count_nonzero(view.classes == PointClass.Q3_CLIPPED) == view.counts.ppg_clip_lower


@pytest.mark.parametrize("lesson", LESSONS, ids=lambda lesson: lesson.key)
def test_a_bound_of_the_wrong_sign_is_refused(demo: DemoBatch, lesson) -> None:
    with pytest.raises(ConfigError, match=r"u_b \(--upper\) must be > 0"):
        lesson.view(demo, upper=-0.1, lower=-0.2)
    with pytest.raises(ConfigError, match=r"u_b \(--upper\) must be > 0"):
        lesson.view(demo, upper=0.0, lower=-0.2)
    with pytest.raises(ConfigError, match=r"l_b \(--lower\) must be < 0"):
        lesson.view(demo, upper=0.2, lower=0.1)
    assert issubclass(ConfigError, ValueError)


def test_an_iteration_outside_the_lesson_is_refused(demo: DemoBatch) -> None:
    with pytest.raises(ValueError, match=r"iterations 0\.\.80"):
        lesson_by_key("ppg-iterations").view(demo, **PAPER_BOUNDS, iteration=81)
    with pytest.raises(ValueError, match="iteration 0 only"):
        lesson_by_key("iteration-0").view(demo, **PAPER_BOUNDS, iteration=3)


def test_the_quadrants_view_has_points_in_all_four_quadrants_and_both_clip_regions(demo: DemoBatch) -> None:
    view = lesson_by_key("quadrants").view(demo, **PAPER_BOUNDS)
    assert view.rule is PPG_CLIP and view.shade_clip_regions
    present = set(np.unique(view.classes).tolist())
    assert {
        PointClass.Q1,
        PointClass.Q1_CLIPPED,
        PointClass.Q2,
        PointClass.Q3,
        PointClass.Q3_CLIPPED,
        PointClass.Q4,
    } <= present


# ---- PPO against PPG -------------------------------------------------------------------------


def test_ppo_and_ppg_disagree_exactly_where_their_gradients_do(demo: DemoBatch) -> None:
    view = lesson_by_key("ppo-vs-ppg").view(demo, **PAPER_BOUNDS)
    assert view.rule is PPG_CLIP and view.faint_rule is PPO_CLIP and view.disagree is not None
    # Clipped = zero gradient of the rule's own objective (Eq. 4 and Eq. 5), by autograd.
    ppg_clipped = per_sample_gradient("ppg", view.advantages, view.log_ratio, **PAPER_BOUNDS) == 0
    ppo_clipped = per_sample_gradient("ppo", view.advantages, view.log_ratio, clip_ratio=view.clip_ratio) == 0
    assert view.disagree.any()
    assert np.array_equal(view.disagree, ppg_clipped ^ ppo_clipped)
    # The paper's lines: +0.1823 and -0.2231 for eps = 0.2; both rules clip only in Q1 and Q3.
    upper_line, lower_line = ppo_clip_lines(view.clip_ratio)
    assert (round(upper_line, 4), round(lower_line, 4)) == (0.1823, -0.2231)
    right, d = view.advantages >= 0, view.log_ratio
    assert not np.any((ppg_clipped | ppo_clipped) & ((~right & (d > 0)) | (right & (d < 0))))
    assert f"they disagree on {int(view.disagree.sum())}" in view.caption


# ---- the runaway -----------------------------------------------------------------------------


def test_ppg_nclip_is_vpg_with_many_steps(demo: DemoBatch) -> None:
    nclip = demo.run("ppg-nclip", **PAPER_BOUNDS, target_kl=None)
    vpg = demo.run("vpg", **PAPER_BOUNDS, target_kl=None, max_iterations=LESSON_ITERATIONS)
    assert np.array_equal(nclip.log_ratio, vpg.log_ratio)


def test_without_a_target_k1_runs_away_and_the_target_stops_it_at_the_first_crossing(demo: DemoBatch) -> None:
    view = lesson_by_key("runaway").view(demo, **PAPER_BOUNDS)
    free, stopped = view.curves["kl_k1_no_target"], view.curves["kl_k1_with_target"]
    assert free.shape == (LESSON_ITERATIONS + 1,)
    assert free[-1] > 100 * TARGET_KL
    # The first step from theta_old may move mean(d) either way (a first-order effect); from
    # then on the unclipped pushes compound and k1 rises at every iteration.
    assert np.all(np.diff(free[1:]) > 0), "k1 grows at every iteration after the first"
    stop = int(view.marks["early_stop_iteration"])
    assert stop < LESSON_ITERATIONS and stopped.shape == (stop + 1,)
    assert stopped[stop] > TARGET_KL and np.all(stopped[:stop] <= TARGET_KL)
    assert stop == int(np.flatnonzero(free > TARGET_KL)[0]), "the first iteration where k1 > target"
    assert np.array_equal(stopped, free[: stop + 1]), "the stopped run is the free run, cut short"
    assert view.rule is NO_CLIP and not np.isin(view.classes, CLIPPED).any()


# ---- the list --------------------------------------------------------------------------------


def test_lesson_list_names_every_lesson_once_in_order() -> None:
    lines = lesson_list().splitlines()
    keys = [line.split(": ", 1)[0] for line in lines]
    assert keys == [lesson.key for lesson in LESSONS] and len(set(keys)) == len(keys) == 6
    assert keys == ["quadrants", "iteration-0", "one-vpg-step", "ppg-iterations", "ppo-vs-ppg", "runaway"]
    for line, lesson in zip(lines, LESSONS, strict=True):
        assert line == f"{lesson.key}: {lesson.title}"
    for lesson in LESSONS:
        assert any(cite in lesson.text for cite in ("Eq.", "Fig.", "Algorithm 1")), f"{lesson.key} cites the paper"
    with pytest.raises(KeyError, match="choose one of quadrants"):
        lesson_by_key("nope")
