"""The facts of docs/algorithms.md about the objectives, KL and entropy, pinned with tensors alone."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from ppg_core.algorithms import ALGORITHMS, CLIP_RULES, NAMES, NO_CLIP, PPG_CLIP, PPO_CLIP, algorithm
from ppg_core.diagnostics import PolicyAt, plane_statistics
from ppg_core.gaussian import gaussian_entropy, gaussian_kl, gaussian_log_prob
from ppg_core.networks import GaussianPolicy
from ppg_core.plane import PointClass, classify_points, plane_counts, ppo_clip_lines
from ppg_core.settings import Settings


def surrogate(name, logp, logp_old, adv, **bounds) -> torch.Tensor:
    """The objective L: the mean of the registry's per-sample terms."""
    return algorithm(name).terms(logp, logp_old, adv, Settings(**bounds)).mean()


def make_batch(seed: int, count: int = 256, obs_dim: int = 5, act_dim: int = 3, hidden: tuple[int, ...] = (16, 16)):
    generator = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    policy = GaussianPolicy(obs_dim, act_dim, hidden, -0.5)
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


def test_ppo_nclip_gradient_equals_vpg_gradient_only_at_theta_old() -> None:
    """grad mean(r A) = mean(r A grad log pi): VPG's at theta_old (r = 1), not after one Adam step.

    A Hopper-shaped batch (15 observations, 3 actions, the default 64x64 policy); PPG-NCLIP's
    gradient stays VPG's after the same step.
    """
    policy, observations, actions, logp_old, adv = make_batch(seed=8, count=400, obs_dim=15, hidden=(64, 64))

    def gradients() -> dict[str, torch.Tensor]:
        grads = {}
        for algo in ("vpg", "ppg-nclip", "ppo-nclip"):
            logp = policy.log_prob(observations, actions)
            grads[algo] = policy_gradient(policy, surrogate(algo, logp, logp_old, adv))
        logp = policy.log_prob(observations, actions)
        ratio = torch.exp(logp - logp_old).detach()
        grads["r A grad log pi"] = policy_gradient(policy, (ratio * adv * logp).mean())
        return grads

    at_old = gradients()
    torch.testing.assert_close(at_old["ppo-nclip"], at_old["vpg"], rtol=1e-5, atol=1e-7)
    optimizer = torch.optim.Adam(policy.parameters(), lr=Settings().pi_lr)
    optimizer.zero_grad()
    (-surrogate("vpg", policy.log_prob(observations, actions), logp_old, adv)).backward()
    optimizer.step()  # theta != theta_old from here on
    after = gradients()
    torch.testing.assert_close(after["ppg-nclip"], after["vpg"], rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(after["ppo-nclip"], after["r A grad log pi"], rtol=1e-5, atol=1e-7)
    departure = (after["ppo-nclip"] - after["vpg"]).norm() / after["vpg"].norm()
    assert departure > 1e-3, f"PPO-NCLIP's gradient should differ from VPG's after a step, by {departure:.2g}"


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
    for algo in ("ppo", "ppg", "ppg-nclip", "ppo-nclip"):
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
    with pytest.raises(ValueError, match="unknown algorithm 'trpo'; choose one of ppg, ppo, vpg, ppg-nclip, ppo-nclip"):
        algorithm("trpo")


def test_the_registry() -> None:
    assert tuple(ALGORITHMS) == NAMES, "every name --algo accepts has a row, and no other"
    assert {name: (row.default_iterations, row.stops_early, row.clip_rule) for name, row in ALGORITHMS.items()} == {
        "ppg": (80, True, PPG_CLIP),
        "ppo": (80, True, PPO_CLIP),
        "vpg": (1, False, NO_CLIP),
        "ppg-nclip": (80, True, NO_CLIP),
        "ppo-nclip": (80, True, NO_CLIP),
    }
    settings = Settings(upper=0.3, lower=-0.1, clip_ratio=0.25)
    assert PPG_CLIP.thresholds(settings) == (0.3, -0.1)
    assert PPO_CLIP.thresholds(settings) == (math.log(1.25), math.log(0.75))
    assert NO_CLIP.thresholds(settings) == (math.inf, -math.inf)
    assert all(CLIP_RULES[rule.name] is rule for rule in (PPG_CLIP, PPO_CLIP, NO_CLIP))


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


def test_a_snapshot_s_statistics_against_formulas_written_out() -> None:
    """plane_statistics against python loops over the samples and the closed-form Gaussian KL per state."""
    policy, observations, actions, logp_old, adv = make_batch(seed=6, count=300, act_dim=2)
    with torch.no_grad():
        mean_old, log_std_old = policy(observations)
        log_std_old = log_std_old.clone()  # the policy returns its parameter itself
        for parameter in policy.parameters():  # a policy some way from theta_old
            parameter.add_(0.1 * torch.randn_like(parameter))
        mean, log_std = policy(observations)
        logp = gaussian_log_prob(actions, mean, log_std)
    bounds = Settings(upper=0.05, lower=-0.05)
    terms = algorithm("ppg").terms(logp, logp_old, adv, bounds)
    d = logp - logp_old
    stats = plane_statistics(advantages=adv, log_ratio=d, terms=terms, policy=PolicyAt(mean, log_std),
                             policy_old=PolicyAt(mean_old, log_std_old), settings=bounds)  # fmt: skip
    count = len(adv)
    a_, d_, t_ = adv.tolist(), d.tolist(), terms.tolist()
    assert stats.objective_pos == pytest.approx(sum(t for a, t in zip(a_, t_, strict=True) if a >= 0) / count, rel=1e-6)
    assert stats.objective_neg == pytest.approx(sum(t for a, t in zip(a_, t_, strict=True) if a < 0) / count, rel=1e-6)
    assert stats.objective == pytest.approx(sum(t_) / count, rel=1e-6)
    assert stats.kl_k1 == pytest.approx(sum(-x for x in d_) / count, rel=1e-6)
    assert stats.mean_d == pytest.approx(sum(d_) / count, rel=1e-6)
    assert stats.kl_k3 == pytest.approx(sum(math.exp(x) - 1 - x for x in d_) / count, rel=1e-5)

    def kl(mu_p, s_p, mu_q, s_q) -> float:  # KL(N(mu_p, s_p^2) || N(mu_q, s_q^2)), one dimension
        return math.log(s_q / s_p) + (s_p**2 + (mu_p - mu_q) ** 2) / (2 * s_q**2) - 0.5

    sigma, sigma_old = torch.exp(log_std).tolist(), torch.exp(log_std_old).tolist()
    rows = list(zip(mean.tolist(), mean_old.tolist(), strict=True))
    forward = sum(kl(m[j], sigma[j], o[j], sigma_old[j]) for m, o in rows for j in range(2)) / count
    reverse = sum(kl(o[j], sigma_old[j], m[j], sigma[j]) for m, o in rows for j in range(2)) / count
    assert stats.kl_exact == pytest.approx(forward, rel=1e-4) and stats.kl_exact_reverse == pytest.approx(
        reverse, rel=1e-4
    )
    assert stats.kl_exact > 1e-4 and stats.kl_exact != pytest.approx(stats.kl_exact_reverse, rel=1e-3)
    assert stats.entropy == pytest.approx(sum(0.5 * math.log(2 * math.pi * math.e * s**2) for s in sigma) / 2, rel=1e-6)
    q1 = sum(a >= 0 and x > 0 for a, x in zip(a_, d_, strict=True))
    clipped_above = sum(a >= 0 and x > 0.05 for a, x in zip(a_, d_, strict=True))
    clipped_below = sum(a < 0 and x < -0.05 for a, x in zip(a_, d_, strict=True))
    ppo_above = sum(a >= 0 and x > math.log(1.2) for a, x in zip(a_, d_, strict=True))
    assert (stats.counts.q1, stats.counts.clipped(PPG_CLIP)) == (q1, (clipped_above, clipped_below))
    assert stats.counts.ppo_clip_upper == ppo_above and stats.counts.clipped(NO_CLIP) == (0, 0)
    assert clipped_above > 0 and clipped_below > 0, "the test needs clipped samples"


def test_k3_estimates_the_reverse_kl_by_monte_carlo() -> None:
    """k1 and k3 of d = log pi - log pi_old over actions drawn from pi_old both estimate KL(pi_old || pi)."""
    generator = torch.Generator().manual_seed(7)
    mean_old, mean = torch.zeros(1, 2), torch.tensor([[0.1, -0.05]])
    log_std_old, log_std = torch.tensor([-0.5, -0.5]), torch.tensor([-0.45, -0.55])
    actions = mean_old + torch.exp(log_std_old) * torch.randn(200_000, 2, generator=generator)
    d = gaussian_log_prob(actions, mean, log_std) - gaussian_log_prob(actions, mean_old, log_std_old)
    count = d.shape[0]
    stats = plane_statistics(advantages=torch.ones(count), log_ratio=d, terms=d, policy=PolicyAt(mean, log_std),
                             policy_old=PolicyAt(mean_old, log_std_old), settings=Settings())  # fmt: skip
    assert stats.kl_k3 == pytest.approx(stats.kl_exact_reverse, rel=0.03)
    assert stats.kl_k1 == pytest.approx(stats.kl_exact_reverse, rel=0.1)
    assert stats.kl_k3 >= 0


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
