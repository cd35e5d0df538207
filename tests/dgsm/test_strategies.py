"""Continual-learning strategies, checked by value on a small model with real past scenarios:
the gradient each one leaves in ``.grad``, what it trains on, and how it allocates memory."""

import pytest
import torch

from dgsm.data import Scenes
from dgsm.errors import DgsmError
from dgsm.gem import (
    GemConfig,
    ProjectedAdam,
    ProjectionCounters,
    flat_gradient,
    trainable_parameters,
)
from dgsm.model import ModelConfig, SocialSTGCNN
from dgsm.predictor import make_optimizer, optimizer_step
from dgsm.strategies import StepContext, concat_scenes, make_strategy
from dgsm.trainer import TrainConfig
from tests.dgsm.test_projected_adam import _scenes
from tests.dgsm.test_trainer import sample_keys

CONFIG = ModelConfig(obs_frames=8, fut_frames=12)
SLACK = 1e-2
"""Cosine by which a GEM-projected gradient may still oppose a past one: the default relative
regulariser (eps 1e-3) leaves active constraints slightly below zero. Conflicts are < -0.1."""


def _short(scenes: Scenes, agents: int = 3) -> Scenes:
    """``scenes`` cut to the small model's 8 observed and 12 future frames, ``agents`` agents."""
    return Scenes(scenes.obs[:, :agents, -8:], scenes.fut[:, :agents, :12], scenes.mask[:, :agents])


# Past scenarios turn the other way from the current one; the last has two agents, not three.
MEMORIES = [
    _short(_scenes(4, 1, turn=-0.6)),
    _short(_scenes(4, 2, turn=-0.3)),
    _short(_scenes(4, 4, turn=0.0), agents=2),
]
BATCH = _short(_scenes(8, 3, turn=0.8))


@pytest.fixture(scope="module")
def learned_past() -> dict:
    """Weights after a few Adam steps on the past scenarios, as when the current one starts."""
    model = SocialSTGCNN(CONFIG, seed=0)
    optimizer = ProjectedAdam(model.parameters(), lr=1e-2)
    past = concat_scenes(MEMORIES)
    for _ in range(6):
        optimizer.zero_grad()
        model.loss(past).backward()
        optimizer.step()
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


@pytest.fixture
def model(learned_past) -> SocialSTGCNN:
    model = SocialSTGCNN(CONFIG, seed=0)
    model.load_state_dict(learned_past)
    return model.train()


def _gradient(model: SocialSTGCNN, loss: torch.Tensor) -> torch.Tensor:
    """d loss / d parameters [P], by autograd, without touching ``.grad``."""
    grads = torch.autograd.grad(loss, trainable_parameters(model))
    return torch.cat([g.reshape(-1) for g in grads])


def _past_gradients(model: SocialSTGCNN) -> torch.Tensor:
    """Each past scenario's memory gradient g_r, [t, P]."""
    return torch.stack([_gradient(model, model.loss(m)) for m in MEMORIES])


def _cosines(rows: torch.Tensor, direction: torch.Tensor) -> torch.Tensor:
    """cos(g_r, direction) for every row g_r of ``rows``."""
    rows = rows.reshape(-1, direction.numel())
    return rows @ direction / (torch.linalg.vector_norm(rows, dim=1) * direction.norm())


def _context(memories, seed: int = 0) -> StepContext:
    generator = torch.Generator().manual_seed(seed)
    return StepContext(list(memories), GemConfig(), ProjectionCounters(), generator, 16)


def _replica(generator: torch.Generator) -> torch.Generator:
    """A generator that will draw what ``generator`` draws next."""
    replica = torch.Generator()
    replica.set_state(generator.get_state())
    return replica


def _memory_losses(model: SocialSTGCNN) -> torch.Tensor:
    """Per-scene losses of the pooled memory [sum of memory sizes], in memory order."""
    return torch.cat([model.scene_losses(m) for m in MEMORIES])


def _relative_change(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).norm() / b.norm())


@pytest.mark.parametrize("name", ["gsm", "dgsm"])
def test_gsm_gradient_opposes_no_past_scenario_before_and_after_clipping(name, model):
    params = trainable_parameters(model)
    g = _gradient(model, model.loss(BATCH))
    G = _past_gradients(model)
    assert _cosines(G, g).min() < -0.1  # the current batch really conflicts with the past
    ctx = _context(MEMORIES)
    model.zero_grad(set_to_none=True)
    loss = make_strategy(name).backward(model, BATCH, ctx)
    torch.testing.assert_close(loss, model.loss(BATCH))
    projected = flat_gradient(params).clone()
    assert ctx.counters.projections == 1
    assert _relative_change(projected, g) > 0.05
    assert _cosines(G, projected).min() >= -SLACK

    # The optimiser gets the same projection, for any direction it may take.
    constrain = ctx.constrain
    assert constrain is not None
    torch.testing.assert_close(constrain(g), projected, rtol=1e-4, atol=1e-6 * float(g.norm()))
    opposing = G[1] - 3 * G[0]
    assert _cosines(G, opposing).min() < -0.1
    assert _cosines(G, constrain(opposing)).min() >= -SLACK

    # Clipping the norm keeps the direction, so the step taken keeps the constraints.
    clip = 0.1 * float(projected.norm())
    cfg = TrainConfig(strategy=name, optimizer="sgd", learning_rate=0.1, clip_norm=clip)
    optimizer = make_optimizer(cfg, model)
    before = torch.cat([p.detach().reshape(-1).clone() for p in params])
    optimizer_step(cfg, model, optimizer, ctx)
    clipped = flat_gradient(params)
    assert float(clipped.norm()) == pytest.approx(clip, rel=1e-3)
    assert _cosines(G, clipped).min() >= -SLACK
    descent = before - torch.cat([p.detach().reshape(-1) for p in params])
    assert _cosines(G, descent).min() >= -SLACK
    assert ctx.constrain is None


def test_agem_gradient_opposes_not_the_mean_gradient_of_the_memory_batch_it_drew(model):
    params = trainable_parameters(model)
    ctx = _context(MEMORIES, seed=3)
    pool = sum(len(m) for m in MEMORIES)
    assert pool <= ctx.batch_size  # the reference batch is as large as the whole pool
    pick = torch.randint(pool, (pool,), generator=_replica(ctx.generator))
    reference = _gradient(model, _memory_losses(model)[pick].mean())
    g = _gradient(model, model.loss(BATCH))
    assert float(_cosines(reference, g)) < -0.1
    model.zero_grad(set_to_none=True)
    make_strategy("agem").backward(model, BATCH, ctx)
    projected = flat_gradient(params).clone()
    assert ctx.counters == ProjectionCounters(calls=1, projections=1)
    assert float(_cosines(reference, projected)) >= -1e-5
    assert float(_cosines(reference, projected - g)) > 0.999  # the change is along the reference

    constrain = ctx.constrain
    assert constrain is not None
    opposing = g - reference
    assert float(_cosines(reference, constrain(opposing))) >= -1e-5
    assert _relative_change(constrain(opposing), opposing) > 0.05


def test_replay_loss_and_gradient_are_those_of_the_batch_plus_its_seeded_memory_samples(model):
    params = trainable_parameters(model)
    ctx = _context(MEMORIES, seed=5)
    memory = _memory_losses(model)
    pick = torch.randint(len(memory), (len(BATCH),), generator=_replica(ctx.generator))
    mixed = torch.cat([model.scene_losses(BATCH), memory[pick]]).mean()
    expected = _gradient(model, mixed)
    batch_only = _gradient(model, model.loss(BATCH))
    model.zero_grad(set_to_none=True)
    loss = make_strategy("replay").backward(model, BATCH, ctx)
    torch.testing.assert_close(loss.detach(), mixed.detach())
    replayed = flat_gradient(params)
    torch.testing.assert_close(replayed, expected, rtol=1e-4, atol=1e-6 * float(expected.norm()))
    assert _relative_change(replayed, batch_only) > 0.05
    assert ctx.constrain is None and ctx.counters.projections == 0


def test_joint_trains_on_every_sample_of_every_past_training_set_and_the_current_one():
    joint = make_strategy("joint").training_set(BATCH, MEMORIES)
    sources = [*MEMORIES, BATCH]
    assert len(joint) == sum(len(s) for s in sources)
    by_key = {key: (s, i) for s in sources for i, key in enumerate(sample_keys(s))}
    assert len(by_key) == len(joint)  # every sample has its own key
    assert sorted(sample_keys(joint)) == sorted(by_key)
    for j, key in enumerate(sample_keys(joint)):
        source, i = by_key[key]
        agents = source.obs.shape[1]
        assert torch.equal(joint.obs[j, :agents], source.obs[i])
        assert torch.equal(joint.fut[j, :agents], source.fut[i])
        assert torch.equal(joint.mask[j, :agents], source.mask[i])
        assert not joint.mask[j, agents:].any()


@pytest.mark.parametrize("name", ["vanilla", "replay", "agem", "gsm", "dgsm"])
def test_strategies_other_than_joint_train_on_the_current_scenario_only(name):
    trained = make_strategy(name).training_set(BATCH, MEMORIES)
    assert len(trained) == len(BATCH)
    for part in ("obs", "fut", "mask"):
        assert torch.equal(getattr(trained, part), getattr(BATCH, part))


def test_vanilla_gradient_is_the_batch_gradient_whatever_the_memories(model):
    params = trainable_parameters(model)
    vanilla = make_strategy("vanilla")
    grads = []
    for memories in (MEMORIES, []):
        ctx = _context(memories)
        model.zero_grad(set_to_none=True)
        vanilla.backward(model, BATCH, ctx)
        grads.append(flat_gradient(params).clone())
        assert ctx.constrain is None and ctx.counters == ProjectionCounters()
    torch.testing.assert_close(grads[0], grads[1])
    torch.testing.assert_close(grads[0], _gradient(model, model.loss(BATCH)))


@pytest.mark.parametrize("name", ["vanilla", "joint"])
def test_strategies_without_memory_allocate_none(name):
    assert make_strategy(name).allocate(3, 300, [2.0, 1.0, 0.5]) == [0, 0, 0]


def test_dgsm_allocates_memory_by_weighted_ckld_and_equally_without_one():
    dgsm = make_strategy("dgsm")
    # m_max = 300 // 3 = 100 to the most divergent; 100 * 1.0 / 2.0 = 50, 100 * 0.5 / 2.0 = 25.
    assert dgsm.allocate(3, 300, [2.0, 1.0, 0.5]) == [100, 50, 25]
    # m_max = 100 // 2 = 50 to the second; 50 * 1 / 3 = 16.7 rounds to 17.
    assert dgsm.allocate(2, 100, [1.0, 3.0]) == [17, 50]
    # Unreliable divergence: 300 // 3 = 100 each.
    assert dgsm.allocate(3, 300, None) == [100, 100, 100]
    assert dgsm.allocate(0, 300, None) == []


@pytest.mark.parametrize("name", ["gsm", "replay", "agem"])
def test_gsm_replay_and_agem_allocate_equal_memory_whatever_the_divergence(name):
    strategy = make_strategy(name)
    assert strategy.allocate(3, 300, [2.0, 1.0, 0.5]) == [100, 100, 100]
    assert strategy.allocate(3, 301, None) == [100, 100, 100]  # 301 // 3
    assert strategy.allocate(0, 300, None) == []


def test_a_second_agem_step_adds_to_the_counters(model):
    ctx = _context(MEMORIES, seed=3)
    agem = make_strategy("agem")
    for _ in range(2):
        model.zero_grad(set_to_none=True)
        agem.backward(model, BATCH, ctx)
    assert ctx.counters == ProjectionCounters(calls=2, projections=2)


def test_concatenated_scenes_are_padded_to_the_widest_with_masked_zero_agents():
    wide, narrow = MEMORIES[0][:1], MEMORIES[2][:2]  # 3 agents, then 2 agents
    joined = concat_scenes([narrow, wide])
    assert joined.obs.shape == (3, 3, 8, 2) and joined.fut.shape == (3, 3, 12, 2)
    assert joined.mask.tolist() == [[True, True, False], [True, True, False], [True, True, True]]
    assert joined.obs[:2, 2].abs().max() == 0 and joined.fut[:2, 2].abs().max() == 0
    torch.testing.assert_close(joined.obs[:2, :2], narrow.obs)
    torch.testing.assert_close(joined.fut[2], wide.fut[0])
    same = concat_scenes([wide, wide])
    assert same.obs.shape == (2, 3, 8, 2)


def test_an_unknown_strategy_name_lists_the_valid_ones():
    with pytest.raises(DgsmError) as error:
        make_strategy("ewc")
    assert str(error.value) == (
        "unknown strategy 'ewc'; valid strategies: vanilla, joint, replay, agem, gsm, dgsm, or "
        "package.module:Class"
    )
