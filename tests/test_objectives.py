"""The facts of algorithms.md about the objectives, KL and entropy, pinned with tensors alone."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from ppg_core.networks import GaussianPolicy
from ppg_core.objectives import (
    PointClass,
    classify_points,
    gaussian_entropy,
    gaussian_kl,
    gaussian_log_prob,
    kl_k1,
    kl_k3,
    mean_log_ratio,
    plane_counts,
    ppo_clip_lines,
    surrogate,
)


def make_batch(seed: int, count: int = 256, obs_dim: int = 5, act_dim: int = 3):
    generator = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    policy = GaussianPolicy(obs_dim, act_dim, (16, 16), -0.5)
    observations = torch.randn(count, obs_dim, generator=generator)
    with torch.no_grad():
        mean, log_std = policy(observations)
        actions = mean + torch.exp(log_std) * torch.randn(count, act_dim, generator=generator)
        logp_old = gaussian_log_prob(actions, mean, log_std)
    adv = torch.randn(count, generator=generator)
    adv = (adv - adv.mean()) / adv.std(unbiased=False)
    return policy, observations, actions, logp_old, adv


def policy_gradient(policy, objective) -> torch.Tensor:
    policy.zero_grad()
    objective.backward()
    return torch.cat([parameter.grad.flatten() for parameter in policy.parameters()])


def perturb(policy: GaussianPolicy, scale: float, seed: int) -> None:
    generator = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        for parameter in policy.parameters():
            parameter.add_(scale * torch.randn(parameter.shape, generator=generator))


@pytest.mark.parametrize("scale", [0.0, 0.05, 0.3])
def test_ppg_nclip_gradient_equals_vpg_gradient_at_any_theta(scale: float) -> None:
    policy, observations, actions, logp_old, adv = make_batch(seed=1)
    perturb(policy, scale, seed=1)  # theta != theta_old when scale > 0
    grads = {}
    for algo in ("vpg", "ppg-nclip"):
        logp = policy.log_prob(observations, actions)
        grads[algo] = policy_gradient(policy, surrogate(algo, logp, logp_old, adv))
    torch.testing.assert_close(grads["ppg-nclip"], grads["vpg"], rtol=1e-5, atol=1e-7)
    assert grads["vpg"].abs().max() > 0


def test_clipped_ppg_samples_have_zero_gradient_and_others_their_vpg_term() -> None:
    policy, observations, actions, logp_old, adv = make_batch(seed=2, count=64)
    perturb(policy, 0.4, seed=2)  # spread the points so that some are clipped
    upper, lower = 0.2, -0.2
    logp = policy.log_prob(observations, actions)
    d = (logp - logp_old).detach()
    clipped = ((adv >= 0) & (d > upper)) | ((adv < 0) & (d < lower))
    assert 0 < int(clipped.sum()) < len(adv), "the test needs clipped and unclipped samples"
    count = len(adv)
    for index in range(count):
        logp = policy.log_prob(observations, actions)
        mask = torch.zeros(count)
        mask[index] = 1.0
        # The gradient of sample i's share of L_PPG: surrogate over a batch where only i counts.
        ppg = policy_gradient(policy, surrogate("ppg", logp, logp_old, adv * mask, upper=upper, lower=lower) * 1.0)
        logp = policy.log_prob(observations, actions)
        vpg = policy_gradient(policy, (logp[index] * adv[index]) / count)
        if clipped[index]:
            assert torch.count_nonzero(ppg) == 0
        else:
            torch.testing.assert_close(ppg, vpg, rtol=1e-5, atol=1e-8)


def test_at_theta_old_all_d_zero_and_ppo_ppg_gradients_equal_vpg() -> None:
    policy, observations, actions, logp_old, adv = make_batch(seed=3)
    logp = policy.log_prob(observations, actions)
    assert torch.equal(logp.detach(), logp_old)  # the same computation: d is exactly 0
    assert surrogate("ppg", logp, logp_old, adv).item() == 0.0
    assert surrogate("ppo", logp, logp_old, adv).item() == pytest.approx(adv.mean().item(), abs=1e-6)
    reference = policy_gradient(policy, surrogate("vpg", policy.log_prob(observations, actions), logp_old, adv))
    for algo in ("ppo", "ppg", "ppg-nclip"):
        grad = policy_gradient(policy, surrogate(algo, policy.log_prob(observations, actions), logp_old, adv))
        torch.testing.assert_close(grad, reference, rtol=1e-5, atol=1e-7)


def test_ppo_clip_lines_in_the_plane() -> None:
    upper, lower = ppo_clip_lines(0.2)
    assert upper == pytest.approx(0.1823, abs=1e-4)
    assert lower == pytest.approx(-0.2231, abs=1e-4)
    # PPO's per-sample gradient vanishes exactly beyond those lines.
    d = torch.tensor([upper - 1e-3, upper + 1e-3, lower + 1e-3, lower - 1e-3], requires_grad=True)
    adv = torch.tensor([1.0, 1.0, -1.0, -1.0])
    surrogate("ppo", d, torch.zeros(4), adv, clip_ratio=0.2).backward()
    assert (d.grad != 0).tolist() == [True, False, True, False]


def test_unknown_algorithm_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown algorithm"):
        surrogate("trpo", torch.zeros(2), torch.zeros(2), torch.zeros(2))  # type: ignore[arg-type]


def test_entropy_at_initialisation_is_0_919_per_dimension() -> None:
    for act_dim in (1, 3, 8):
        policy = GaussianPolicy(4, act_dim, (64, 64), -0.5)
        assert gaussian_entropy(policy.log_std).item() == pytest.approx(0.9189, abs=1e-4)


def test_exact_kl_agrees_with_monte_carlo() -> None:
    generator = torch.Generator().manual_seed(4)
    mean_p, mean_q = torch.randn(1, 3, generator=generator), torch.randn(1, 3, generator=generator)
    log_std_p, log_std_q = torch.tensor([-0.5, -0.2, 0.1]), torch.tensor([-0.4, -0.6, 0.0])
    exact = gaussian_kl(mean_p, log_std_p, mean_q, log_std_q).item()
    samples = mean_p + torch.exp(log_std_p) * torch.randn(400_000, 3, generator=generator)
    estimate = (
        (gaussian_log_prob(samples, mean_p, log_std_p) - gaussian_log_prob(samples, mean_q, log_std_q)).mean().item()
    )
    assert exact > 0
    assert estimate == pytest.approx(exact, rel=0.02)
    assert gaussian_kl(mean_p, log_std_p, mean_p, log_std_p).item() == pytest.approx(0.0, abs=1e-7)


def test_the_snapshots_two_way_kl_is_the_same_sum_as_gaussian_kl() -> None:
    from ppg_core.diagnostics import _kl_both_ways

    generator = torch.Generator().manual_seed(5)
    mean, mean_old = torch.randn(500, 4, generator=generator), torch.randn(500, 4, generator=generator)
    log_std, log_std_old = torch.tensor([-0.5, -0.2, 0.1, 0.3]), torch.tensor([-0.4, -0.6, 0.0, 0.2])
    mean_gap = (mean - mean_old).square().mean(dim=0).numpy()
    forward, reverse = _kl_both_ways(mean_gap, log_std.numpy(), log_std_old.numpy())
    assert forward == pytest.approx(gaussian_kl(mean, log_std, mean_old, log_std_old).item(), rel=1e-5)
    assert reverse == pytest.approx(gaussian_kl(mean_old, log_std_old, mean, log_std).item(), rel=1e-5)
    assert forward != pytest.approx(reverse, rel=1e-3), "KL is not symmetric: the test can tell them apart"


def test_a_snapshot_s_statistics_equal_the_reference_functions() -> None:
    """plane_statistics works in numpy; the torch functions of objectives are the reference."""
    from ppg_core.diagnostics import EpochConstants, plane_statistics
    from ppg_core.objectives import surrogate_terms

    policy, observations, actions, logp_old, adv = make_batch(seed=6, count=2000, act_dim=4)
    with torch.no_grad():
        mean_old, log_std_old = policy(observations)
        log_std_old = log_std_old.clone()  # the policy returns its parameter itself
        for parameter in policy.parameters():  # a policy some way from theta_old
            parameter.add_(0.05 * torch.randn_like(parameter))
        mean, log_std = policy(observations)
        logp = gaussian_log_prob(actions, mean, log_std)
    terms = surrogate_terms("ppg", logp, logp_old, adv)
    d = logp - logp_old
    constants = EpochConstants.of(adv, mean_old, log_std_old)
    stats = plane_statistics(constants, log_ratio=d, terms=terms, mean=mean, log_std=log_std, upper=0.2, lower=-0.2,
                             clip_ratio=0.2)  # fmt: skip
    right = adv >= 0
    assert stats.objective == pytest.approx(surrogate("ppg", logp, logp_old, adv).item(), rel=1e-5)
    assert stats.objective_pos == pytest.approx((terms * right).sum().item() / 2000, rel=1e-5)
    assert stats.objective_neg == pytest.approx((terms * ~right).sum().item() / 2000, rel=1e-5)
    assert stats.kl_k1 == pytest.approx(kl_k1(d).item(), rel=1e-5) and stats.mean_d == -stats.kl_k1
    assert stats.kl_k3 == pytest.approx(kl_k3(d).item(), rel=1e-5)
    assert stats.kl_exact == pytest.approx(gaussian_kl(mean, log_std, mean_old, log_std_old).item(), rel=1e-5)
    assert stats.kl_exact_reverse == pytest.approx(gaussian_kl(mean_old, log_std_old, mean, log_std).item(), rel=1e-5)
    assert stats.entropy == pytest.approx(gaussian_entropy(log_std).item(), rel=1e-6)
    assert stats.counts == plane_counts(adv, d, upper=0.2, lower=-0.2, clip_ratio=0.2)
    assert stats.kl_exact > 1e-4 and stats.counts.ppg_clip_upper > 0 and stats.counts.ppg_clip_lower > 0
    assert stats.kl_exact != pytest.approx(stats.kl_exact_reverse, rel=1e-3), "the std moved too"


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-3, 3), min_size=1, max_size=64))
def test_kl_estimators(values: list[float]) -> None:
    d = torch.tensor(values, dtype=torch.float64)
    assert kl_k1(d).item() == pytest.approx(-mean_log_ratio(d).item())
    assert kl_k3(d).item() >= 0.0


@settings(max_examples=100, deadline=None)
@given(
    st.lists(
        st.tuples(st.floats(-5, 5), st.sampled_from([-0.5, -0.2, -0.1, 0.0, 0.1, 0.2, 0.5])), min_size=1, max_size=50
    ),
    st.floats(0.05, 0.4),
    st.floats(-0.4, -0.05),
)
def test_counts_add_up_and_classes_match_the_rule(points, upper: float, lower: float) -> None:
    adv = np.array([point[0] for point in points], dtype=np.float32)
    d = np.array([point[1] for point in points], dtype=np.float32)
    counts = plane_counts(torch.from_numpy(adv), torch.from_numpy(d), upper=upper, lower=lower, clip_ratio=0.2)
    assert counts.q1 + counts.q2 + counts.q3 + counts.q4 + counts.axis == len(points)
    classes = classify_points(adv, d, upper_line=upper, lower_line=lower)
    assert int((classes == PointClass.Q1_CLIPPED).sum()) == counts.ppg_clip_upper
    assert int((classes == PointClass.Q3_CLIPPED).sum()) == counts.ppg_clip_lower
    assert int(np.isin(classes, [PointClass.Q1, PointClass.Q1_CLIPPED]).sum()) == counts.q1
    # Q2 and Q4 are never clipped: the clipped classes only hold the desired directions.
    clipped = np.isin(classes, [PointClass.Q1_CLIPPED, PointClass.Q3_CLIPPED])
    assert np.all(((adv >= 0) & (d > upper)) | ((adv < 0) & (d < lower)) == clipped)
    assert math.isfinite(counts.ppo_clip_upper)
