"""Traffic divergence: condition features, MDN densities, Monte-Carlo KL and (weighted) CKLD."""

import warnings
from dataclasses import replace

import numpy as np
import pytest
import torch

from dgsm import divergence as div
from dgsm.divergence import (
    DivergenceCases,
    DivergenceConfig,
    DivergenceWarning,
    EstimateCache,
    GaussianMixture,
    Spread,
    build_cases,
    ckld,
    ckld_matrix,
    fit_mdns,
    fit_scenario,
    log_ratios,
    measure_divergence,
)
from dgsm.errors import DgsmError

SMALL = DivergenceConfig(
    n_components=2,
    hidden_sizes=(16,),
    epochs=60,
    batch_size=100,
    learning_rate=1e-2,
    lr_decay=0.95,
    n_mc=64,
    min_cases=0,
    repeats=1,
)
"""A tiny MDN fitted once per scenario so the tests stay fast."""


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """Tiny models run fastest on one thread, and the shared machine stays responsive."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def windows(n_scenes: int, n_agents: int, seed: int, frames: int = 60, spread: float = 20.0):
    """Random-walk scenes [S, A, frames, 2] (metres, starts within +-spread) all agents present."""
    rng = np.random.default_rng(seed)
    start = rng.uniform(-spread, spread, (n_scenes, n_agents, 1, 2))
    velocity = rng.normal(0, 5, (n_scenes, n_agents, 1, 2))
    steps = velocity * 0.1 + rng.normal(0, 0.05, (n_scenes, n_agents, frames, 2))
    positions = start + np.cumsum(steps, axis=2)
    return positions.astype(np.float32), np.ones((n_scenes, n_agents), dtype=bool)


def reference_laplacian(positions: np.ndarray, mask: np.ndarray, config: DivergenceConfig):
    """L = D - A [N, N] of one scene over the N nearest vehicles, written out step by step."""
    history_frames = list(range(config.obs_frames - 1, -1, -config.history_stride))[::-1]
    last = positions[:, config.obs_frames - 1]
    others = [a for a in range(1, len(mask)) if mask[a]]
    others.sort(key=lambda a: np.linalg.norm(last[a] - last[0]))
    nodes = ([0] + others)[: config.n_vehicles]
    n = config.n_vehicles
    weights = config.decay ** np.arange(len(history_frames) - 1, -1, -1.0)
    adjacency = np.zeros((n, n))
    for i in range(n):
        for j in range(n):
            if i < len(nodes) and j < len(nodes):
                gaps = [
                    np.linalg.norm(positions[nodes[i], f] - positions[nodes[j], f])
                    for f in history_frames
                ]
                distance = float(np.dot(weights, gaps) / weights.sum())
            else:
                distance = config.missing_distance
            adjacency[i, j] = np.exp(-distance)
    return np.diag(adjacency.sum(1)) - adjacency


def test_condition_and_future_shapes():
    positions, mask = windows(10, 7, seed=0)
    cases = build_cases(positions, mask)
    config = DivergenceConfig()
    assert cases.condition.shape == (70, 2 * 9 + 3 * 5) == (70, config.condition_size)
    assert cases.future.shape == (70, 40) == (70, config.future_size)
    assert cases.condition.dtype == cases.future.dtype == torch.float32
    other = DivergenceConfig(obs_frames=10, fut_frames=20, n_vehicles=4, n_eigenvectors=2)
    small = build_cases(*windows(3, 2, seed=1, frames=30), other)
    assert small.condition.shape == (6, 2 * 4 + 2 * 4)
    assert small.future.shape == (6, 20)
    empty = build_cases(*windows(0, 3, seed=2))
    assert empty.condition.shape == (0, config.condition_size)
    assert empty.future.shape == (0, config.future_size)


def reference_case(positions: np.ndarray, mask: np.ndarray, config: DivergenceConfig):
    """The single-target case of agent 0 of one window [A, T, 2], written out step by step."""
    history_frames = list(range(config.obs_frames - 1, -1, -config.history_stride))[::-1]
    future_frames = list(range(config.obs_frames + 1, config.obs_frames + config.fut_frames, 2))
    origin = positions[0, config.obs_frames - 1]
    past = positions[0, history_frames[:-1]] - origin
    future = positions[0, future_frames] - origin
    values, vectors = np.linalg.eigh(reference_laplacian(positions, mask, config))
    assert np.diff(values).min() > 1e-6, "a test window with repeated eigenvalues"
    top = vectors[:, ::-1][:, : config.n_eigenvectors].T
    top = top * np.sign(top[np.arange(len(top)), np.abs(top).argmax(1)])[:, None]
    return np.concatenate([past.ravel(), top.ravel()]), future.ravel()


def moved_first(positions: np.ndarray, mask: np.ndarray, agent: int):
    """One window with ``agent`` moved to index 0, the others in their order."""
    order = [agent] + [a for a in range(len(mask)) if a != agent]
    return positions[order].astype(np.float64), mask[order]


def test_every_agent_is_a_target_with_the_single_target_construction_around_it():
    config = DivergenceConfig()
    positions, mask = windows(3, 7, seed=7, spread=3.0)
    mask[2, 5:] = False
    cases = build_cases(positions, mask, config)
    expected = [(s, a) for s in range(3) for a in range(7) if mask[s, a]]
    assert len(cases) == len(expected) == 7 + 7 + 5
    for row, (scene, agent) in enumerate(expected):
        window = moved_first(positions[scene], mask[scene], agent)
        condition, future = reference_case(*window, config)
        np.testing.assert_allclose(cases.condition[row], condition, rtol=0, atol=1e-4)
        np.testing.assert_allclose(cases.future[row], future, rtol=0, atol=1e-4)


def test_an_agent_with_a_nan_or_masked_out_frame_gives_no_case():
    config = DivergenceConfig()
    positions, mask = windows(1, 6, seed=8, spread=3.0)
    positions[0, 2, 50] = np.nan
    positions[0, 5, 3] = np.nan
    mask[0, 4] = False
    cases = build_cases(positions, mask, config)
    assert len(cases) == 3
    # agent 2 (NaN in its future only) is still a neighbour; agent 5 (NaN in its history) is not
    neighbours = mask[0].copy()
    neighbours[5] = False
    for row, agent in enumerate((0, 1, 3)):
        condition, future = reference_case(*moved_first(positions[0], neighbours, agent), config)
        np.testing.assert_allclose(cases.condition[row], condition, rtol=0, atol=1e-4)
        np.testing.assert_allclose(cases.future[row], future, rtol=0, atol=1e-4)


def same_rows(a: torch.Tensor, b: torch.Tensor, atol: float) -> bool:
    """Whether the rows of ``a`` and ``b`` are the same multiset (up to ``atol``)."""
    if a.shape != b.shape:
        return False
    nearest = torch.cdist(a.double(), b.double()).min(dim=1)
    return bool((nearest.values < atol).all()) and len(set(nearest.indices.tolist())) == len(a)


def test_the_order_of_agents_does_not_change_the_set_of_cases():
    positions, mask = windows(8, 7, seed=3)
    mask[:, 5:] = False
    mask[3, 2] = False
    positions[:, 6] = np.nan
    order = np.array([4, 0, 6, 2, 5, 1, 3])
    base = build_cases(positions, mask)
    shuffled = build_cases(positions[:, order], mask[:, order])
    assert len(base) == 8 * 5 - 1
    both = [torch.cat([c.condition, c.future], 1) for c in (base, shuffled)]
    assert same_rows(both[0], both[1], atol=1e-4)


def test_history_and_future_are_relative_to_the_last_observed_position():
    frames = np.arange(60, dtype=np.float32)
    positions = np.zeros((1, 1, 60, 2), np.float32)
    positions[0, 0, :, 0] = 100.0 + 1.5 * frames
    positions[0, 0, :, 1] = -7.0
    cases = build_cases(positions, np.ones((1, 1), bool))
    history = cases.condition[0, :18].reshape(9, 2)
    future = cases.future[0].reshape(20, 2)
    np.testing.assert_allclose(history[:, 0], 1.5 * (np.arange(1, 19, 2) - 19))
    np.testing.assert_allclose(future[:, 0], 1.5 * np.arange(2, 41, 2))
    np.testing.assert_allclose(history[:, 1], 0.0)
    np.testing.assert_allclose(future[:, 1], 0.0)


def test_eigenvectors_are_the_top_eigenvectors_of_a_step_by_step_laplacian():
    config = DivergenceConfig()
    positions, mask = windows(6, 8, seed=2, spread=3.0)
    mask[1, 3:] = False
    mask[2, 1:] = False
    cases = build_cases(positions, mask, config)
    first_of_window = np.cumsum(mask.sum(1)) - mask.sum(1)
    eigen = cases.condition[first_of_window, 18:].reshape(6, 3, 5).numpy()
    for scene in range(6):
        laplacian = reference_laplacian(positions[scene].astype(np.float64), mask[scene], config)
        values, vectors = np.linalg.eigh(laplacian)
        top_values, top_vectors = values[::-1][:3], vectors[:, ::-1][:, :3].T
        gaps = np.abs(np.subtract.outer(values[::-1], values[::-1])) + np.eye(5)
        for i, got in enumerate(eigen[scene]):
            assert np.linalg.norm(got) == pytest.approx(1.0, abs=1e-5)
            np.testing.assert_allclose(laplacian @ got, top_values[i] * got, atol=1e-5)
            assert got[np.argmax(np.abs(got))] > 0
            if gaps[i].min() > 1e-3:
                assert abs(float(got @ top_vectors[i])) == pytest.approx(1.0, abs=1e-5)


@pytest.mark.determinism
def test_cases_are_deterministic_and_do_not_depend_on_the_chunk_size():
    positions, mask = windows(8, 7, seed=3)
    mask[:, 5:] = False
    base = build_cases(positions, mask)
    assert torch.equal(build_cases(positions, mask).condition, base.condition)
    chunked = build_cases(positions, mask, DivergenceConfig(case_chunk=3))
    assert torch.equal(chunked.condition, base.condition)
    assert torch.equal(chunked.future, base.future)


def test_more_cases_than_max_cases_are_a_seeded_uniform_subsample():
    positions, mask = windows(10, 4, seed=9)
    config = DivergenceConfig(max_cases=12, min_cases=0)
    full = build_cases(positions, mask)
    capped = build_cases(positions, mask, config, seed=5)
    assert len(full) == 40 and len(capped) == 12
    again = build_cases(positions, mask, config, seed=5)
    assert torch.equal(again.condition, capped.condition)
    assert torch.equal(again.future, capped.future)
    other = build_cases(positions, mask, config, seed=6)
    assert not torch.equal(other.future, capped.future)
    rows = {tuple(row) for row in full.future.tolist()}
    assert all(tuple(row) in rows for row in capped.future.tolist())
    picked = [r for r, row in enumerate(full.future.tolist()) if row in capped.future.tolist()]
    assert picked == sorted(picked) and len(picked) == 12
    assert torch.equal(full.future[picked], capped.future)
    uncapped = build_cases(positions, mask, DivergenceConfig(max_cases=40, min_cases=0), seed=5)
    assert torch.equal(uncapped.future, full.future)


def test_eigenvector_signs_survive_translation_and_rotation_of_the_scene():
    positions, mask = windows(8, 6, seed=4)
    angle = 0.7
    rotation = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    moved = (positions @ rotation.T + np.array([500.0, -300.0])).astype(np.float32)
    eigen = build_cases(positions, mask).condition[:, 18:]
    eigen_moved = build_cases(moved, mask).condition[:, 18:]
    torch.testing.assert_close(eigen_moved, eigen, rtol=0, atol=1e-4)


def test_missing_neighbours_sit_at_the_missing_distance():
    positions, mask = windows(4, 1, seed=5)
    alone = build_cases(positions, mask)
    padded_positions = np.concatenate([positions, np.full((4, 3, 60, 2), np.nan, np.float32)], 1)
    padded_mask = np.concatenate([mask, np.zeros((4, 3), bool)], 1)
    padded = build_cases(padded_positions, padded_mask)
    torch.testing.assert_close(padded.condition, alone.condition)
    far = DivergenceConfig(missing_distance=50.0)
    assert not torch.allclose(build_cases(positions, mask, far).condition, alone.condition)


@pytest.mark.parametrize(
    ("shape", "mask_shape", "fragment"),
    [
        ((2, 3, 59, 2), (2, 3), "positions"),
        ((2, 3, 60, 3), (2, 3), "positions"),
        ((2, 3, 60, 2), (2, 4), "mask"),
    ],
)
def test_bad_windows_raise(shape, mask_shape, fragment):
    with pytest.raises(DgsmError, match=fragment):
        build_cases(np.zeros(shape, np.float32), np.ones(mask_shape, bool))


def random_mixture(n: int, k: int, d: int, seed: int) -> GaussianMixture:
    generator = torch.Generator().manual_seed(seed)
    return GaussianMixture(
        torch.log_softmax(torch.randn(n, k, generator=generator), -1),
        3 * torch.randn(n, k, d, generator=generator),
        0.2 + torch.rand(n, k, d, generator=generator),
    )


def test_mixture_log_density_matches_torch_distributions():
    mixture = random_mixture(5, 4, 3, seed=0)
    y = torch.randn(5, 7, 3) * 3
    reference = (
        torch.distributions.MixtureSameFamily(
            torch.distributions.Categorical(logits=mixture.log_weights),
            torch.distributions.Independent(
                torch.distributions.Normal(mixture.means, mixture.scales), 1
            ),
        )
        .log_prob(y.transpose(0, 1))
        .transpose(0, 1)
    )
    torch.testing.assert_close(mixture.log_prob_many(y).float(), reference, rtol=1e-5, atol=1e-4)


def test_mixture_samples_have_the_mixture_mean():
    mixture = random_mixture(2, 3, 2, seed=1)
    draws = mixture.sample(40_000, torch.Generator().manual_seed(0))
    expected = (mixture.log_weights.exp()[..., None] * mixture.means).sum(1)
    torch.testing.assert_close(draws.mean(1), expected, rtol=0, atol=0.06)


def test_monte_carlo_kld_of_two_gaussians_matches_the_analytic_value():
    mean_p, scale_p = torch.tensor([[0.0, 1.0, -2.0]]), torch.tensor([[1.0, 0.5, 2.0]])
    mean_q, scale_q = torch.tensor([[0.5, 0.0, -1.0]]), torch.tensor([[1.5, 0.7, 1.0]])
    p = GaussianMixture(torch.zeros(1, 1), mean_p[:, None], scale_p[:, None])
    q = GaussianMixture(torch.zeros(1, 1), mean_q[:, None], scale_q[:, None])
    analytic = (
        0.5
        * (
            2 * torch.log(scale_q / scale_p)
            + (scale_p**2 + (mean_p - mean_q) ** 2) / scale_q**2
            - 1
        ).sum()
    )
    ratio_q, ratio_p = log_ratios(p, [q, p], 200_000, torch.Generator().manual_seed(0))
    assert float(ratio_q.mean(-1)[0]) == pytest.approx(float(analytic), rel=0.02)
    assert float(ratio_p.abs().max()) == 0.0


def linear_cases(n: int, seed: int, shift: float = 0.0, scale: float = 1.0) -> DivergenceCases:
    """Conditions [n, 3] ~ N(0, 1); futures [n, 4] = a linear map of them (+ shift) + noise."""
    rng = np.random.default_rng(seed)
    condition = rng.normal(size=(n, 3))
    mixing = np.array([[1.0, 0.5, 0.0, 2.0], [0.0, 1.0, -1.0, 0.5], [0.3, 0.0, 1.0, 1.0]])
    future = scale * (condition @ mixing + 0.3 * rng.normal(size=(n, 4))) + shift
    return DivergenceCases(torch.tensor(condition), torch.tensor(future))


def test_ckld_of_a_scenario_with_itself_is_zero_and_grows_with_a_shift_of_futures():
    base = fit_scenario(linear_cases(600, seed=0), SMALL, seed=0)
    assert ckld(base, base, SMALL, seed=0).mean == 0.0
    resample = fit_scenario(linear_cases(600, seed=1), SMALL, seed=1)
    shifted = [fit_scenario(linear_cases(600, seed=1, shift=s), SMALL, seed=1) for s in (1.0, 3.0)]
    scaled = fit_scenario(linear_cases(600, seed=1, scale=2.0), SMALL, seed=1)
    floor = ckld(base, resample, SMALL, seed=0).mean
    near, far = (ckld(base, other, SMALL, seed=0).mean for other in shifted)
    assert 0 <= floor < 0.2 * near
    assert near < far
    assert ckld(base, scaled, SMALL, seed=0).mean > 5 * floor


@pytest.mark.determinism
def test_same_seed_gives_identical_results_and_another_seed_differs():
    cases = linear_cases(300, seed=0)
    first, second, other = (fit_mdns([cases], SMALL, [seed]).model for seed in (7, 7, 8))
    for name, value in first.state_dict().items():
        assert torch.equal(value, second.state_dict()[name]), name
    assert not torch.equal(first.weights[-1], other.weights[-1])
    past = [linear_cases(300, seed=1, shift=1.0)]
    reports = [measure_divergence(cases, past, SMALL, seed) for seed in (3, 3, 4)]
    assert reports[0].weighted.mean.tobytes() == reports[1].weighted.mean.tobytes()
    assert reports[0].weighted.mean.tobytes() != reports[2].weighted.mean.tobytes()


@pytest.mark.determinism
def test_an_mdn_fitted_beside_others_is_the_one_fitted_alone():
    small, large = linear_cases(250, seed=0), linear_cases(700, seed=1, shift=2.0)
    alone = fit_mdns([small], SMALL, [5])
    together = fit_mdns([large, small, large], SMALL, [6, 5, 7])
    for name, value in alone.model.state_dict().items():
        assert torch.equal(value[0], together.model.state_dict()[name][1]), name
    assert alone.heldout_nll[0] == together.heldout_nll[1]
    assert alone.best_epoch[0] == together.best_epoch[1]


def test_the_fused_mixture_loss_has_the_gradient_of_the_direct_formula():
    generator = torch.Generator().manual_seed(0)
    k, d = 3, 4
    out = torch.randn(6, k * (1 + 2 * d), generator=generator, dtype=torch.float64)
    out[:, k + k * d :] *= 0.3
    out[0, -1] = -9.0  # under the floor log(1e-3): no gradient reaches it
    y = torch.randn(6, d, generator=generator, dtype=torch.float64)
    fused = out.clone().requires_grad_()
    direct = out.clone().requires_grad_()
    div._HeadLogProb.apply(fused, y, k, 1e-3).sum().backward()
    div._mixture(direct, k, 1e-3).log_prob_many(y[:, None]).sum().backward()
    torch.testing.assert_close(fused.grad, direct.grad)
    assert fused.grad[0, -1] == 0.0
    assert torch.autograd.gradcheck(lambda o: div._HeadLogProb.apply(o, y, k, 1e-3), [fused])


def test_the_stacked_adam_follows_torch_adam_and_leaves_other_models_alone():
    generator = torch.Generator().manual_seed(0)
    params = [torch.randn(2, 3, 4, generator=generator)]
    reference = params[0][1].clone().requires_grad_()
    torch_adam = torch.optim.Adam([reference], lr=0.01)
    ours = div._Adam([params[0].clone()], 0.01)
    for _ in range(5):
        grad = torch.randn(3, 4, generator=generator)
        reference.grad = grad.clone()
        torch_adam.step()
        ours.step(torch.tensor([1]), [grad[None]])
        torch.testing.assert_close(ours.params[0][1], reference.detach())
    assert torch.equal(ours.params[0][0], params[0][0])


def test_held_out_cases_are_never_trained_on_and_the_rest_is_resampled():
    cases = linear_cases(400, seed=0)
    for resample in (False, True):
        train, held = div._split(cases, SMALL, seed=3, resample=resample)
        assert len(held) == 40 and len(train) == 360
        held_rows = {tuple(row) for row in held.condition.tolist()}
        train_rows = [tuple(row) for row in train.condition.tolist()]
        assert not held_rows & set(train_rows)
        assert (len(set(train_rows)) < 360) == resample


def test_the_reported_held_out_nll_is_the_kept_models_nll_of_its_held_out_cases():
    cases = linear_cases(500, seed=2)
    fit = fit_mdns([cases], SMALL, [4])
    _, held = div._split(cases, SMALL, seed=4, resample=False)
    nll = -fit.model(held.condition).log_prob_many(held.future[None, :, None])[0, :, 0].mean()
    assert fit.heldout_nll[0] == pytest.approx(float(nll), abs=1e-4)
    assert 1 <= fit.best_epoch[0] <= SMALL.epochs


def test_early_stopping_marks_a_stalled_fit_converged_and_a_cut_short_one_not():
    cases = linear_cases(600, seed=0)
    stalled = fit_mdns([cases], SMALL, [1])
    assert stalled.converged[0] and stalled.best_epoch[0] + SMALL.patience < SMALL.epochs
    short = replace(SMALL, epochs=3, min_cases=500)
    assert not fit_mdns([cases], short, [1]).converged[0]
    with pytest.warns(DivergenceWarning, match="did not converge in 3 epochs"):
        report = measure_divergence(cases, [linear_cases(600, 1)], short, seed=0)
    assert not report.reliable and "did not converge" in report.reason


@pytest.mark.parametrize("min_epochs, trained", [(1, 2), (7, 7)])
def test_early_stopping_waits_for_min_epochs(monkeypatch, min_epochs, trained):
    evaluated = []
    heldout_nll = div._heldout_nll
    monkeypatch.setattr(
        div, "_heldout_nll", lambda *args: evaluated.append(1) or heldout_nll(*args)
    )
    never_better = replace(SMALL, patience=1, min_improvement=1e9, min_epochs=min_epochs)
    fit = fit_mdns([linear_cases(300, seed=0)], never_better, [1])
    assert fit.converged[0] and fit.best_epoch[0] == 1
    assert len(evaluated) == trained


def test_repeats_give_each_ckld_a_spread_and_one_repeat_a_point():
    current, past = linear_cases(500, seed=0), linear_cases(500, seed=1, shift=1.0)
    spread = measure_divergence(current, [past], replace(SMALL, repeats=4), seed=0)
    for part in (spread.weighted, spread.to_past, spread.from_past):
        assert part.low[0] < part.mean[0] < part.high[0]
    single = measure_divergence(current, [past], SMALL, seed=0)
    assert single.weighted.low[0] == single.weighted.mean[0] == single.weighted.high[0]
    repeats = np.array([1.0, 2.0, 3.0, 10.0])
    interval = Spread.of(repeats, 0.9)
    assert (interval.low, interval.mean, interval.high) == pytest.approx((1.15, 4.0, 8.95))


def test_the_monte_carlo_change_shrinks_with_more_draws():
    current = fit_scenario(linear_cases(400, seed=0), SMALL, seed=0)
    past = fit_scenario(linear_cases(400, seed=1, scale=1.5), SMALL, seed=1)
    few, many = (
        measure_divergence(current, [past], replace(SMALL, n_mc=n), seed=2).mc_change[0]
        for n in (2, 2000)
    )
    assert 0 < many < few / 10 and many < SMALL.mc_tolerance


def test_weighted_ckld_weighs_the_two_directions():
    current = fit_scenario(linear_cases(400, seed=0), SMALL, seed=0)
    past = fit_scenario(linear_cases(400, seed=1, scale=1.5), SMALL, seed=1)
    precise = replace(SMALL, n_mc=2000)
    forward = ckld(current, past, precise, seed=5).mean
    backward = ckld(past, current, precise, seed=6).mean
    assert forward != pytest.approx(backward, rel=0.1)
    for weight in (1.0, 0.0, 0.6):
        config = replace(precise, weight_current=weight)
        measured = measure_divergence(current, [past], config, seed=9).weighted.mean[0]
        assert measured == pytest.approx(weight * forward + (1 - weight) * backward, rel=0.02)


def test_ckld_matrix_holds_both_directions_with_zero_diagonal():
    estimates = [fit_scenario(linear_cases(300, seed=s, shift=s), SMALL, seed=s) for s in range(3)]
    matrix = ckld_matrix(estimates, SMALL, seed=0)
    values = matrix.ckld.mean
    assert values.shape == (3, 3)
    np.testing.assert_array_equal(np.diag(values), 0.0)
    assert (values[~np.eye(3, dtype=bool)] > 0).all()
    assert values[0, 2] > values[0, 1]
    weighted = matrix.weighted.mean
    assert weighted[0, 1] == pytest.approx(0.6 * values[0, 1] + 0.4 * values[1, 0])


def test_too_few_cases_warn_and_flag_the_result_unreliable():
    config = replace(SMALL, min_cases=500)
    with pytest.warns(DivergenceWarning, match="min_cases=500"):
        report = measure_divergence(linear_cases(200, 0), [linear_cases(600, 1)], config, seed=0)
    assert not report.reliable and "200 divergence cases < min_cases=500" in report.reason
    assert report.n_cases == (200, 600)
    with warnings.catch_warnings():
        warnings.simplefilter("error", DivergenceWarning)
        report = measure_divergence(linear_cases(600, 0), [linear_cases(600, 1)], config, seed=0)
    assert report.reliable and report.reason == ""
    assert report.weighted.mean.shape == report.to_past.mean.shape == (1,)


def test_the_estimate_cache_refits_only_when_the_cases_change(fit_counts):
    calls = fit_counts
    cache = EstimateCache(seed=3)
    cases = linear_cases(200, seed=0)
    (first,) = cache.estimates(["a"], [cases], SMALL)
    same = DivergenceCases(cases.condition.clone(), cases.future)
    assert cache.estimates(["a"], [same], SMALL)[0] is first
    assert calls == [200]
    changed = DivergenceCases(cases.condition.clone(), cases.future.clone())
    changed.future[17, 2] += 0.5
    assert cache.estimates(["a"], [changed], SMALL)[0] is not first
    assert cache.estimates(["a"], [linear_cases(150, seed=0)], SMALL)[0] is not first
    other_config = replace(SMALL, n_mc=32)
    cache.estimates(["a", "b"], [linear_cases(150, seed=0)] * 2, other_config)
    assert calls == [200, 200, 150, 150, 150]


def test_a_cached_estimate_is_the_fresh_fit_and_is_used_as_it_is(fit_counts):
    cases, past = linear_cases(200, seed=0), linear_cases(200, seed=1, shift=1.0)
    (cached,) = EstimateCache(seed=3).estimates(["past"], [past], SMALL)
    _, fresh = EstimateCache(seed=3).estimates(["other", "past"], [cases, past], SMALL)
    for name, value in cached.model.state_dict().items():
        assert torch.equal(value, fresh.model.state_dict()[name]), name
    calls = fit_counts
    del calls[:]  # count from here: the fits above are the set-up
    report = measure_divergence(cases, [cached], SMALL, seed=4)
    assert calls == [200]
    again = measure_divergence(cases, [fresh], SMALL, seed=4)
    assert report.weighted.mean.tobytes() == again.weighted.mean.tobytes()
    current = fit_scenario(cases, SMALL, seed=9)
    del calls[:]
    both = measure_divergence(current, [cached], SMALL, seed=4)
    assert calls == [] and both.n_cases == (200, 200)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("n_eigenvectors", 6),
        ("decay", 0.0),
        ("weight_current", 1.5),
        ("epochs", 0),
        ("repeats", 0),
        ("patience", 0),
        ("holdout_fraction", 0.0),
        ("holdout_fraction", 0.6),
        ("interval", 1.0),
        ("lr_decay", 1.5),
        ("mc_tolerance", 0.0),
        ("min_improvement", -1.0),
        ("hidden_sizes", (0,)),
        ("max_cases", 1),
        ("max_cases", 5999),
        ("case_chunk", 0),
    ],
)
def test_bad_config_raises_naming_the_field(field, value):
    with pytest.raises(DgsmError, match=field):
        DivergenceConfig(**{field: value})
