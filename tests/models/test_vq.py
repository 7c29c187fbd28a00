"""Vector quantiser: no collapse on a 64-mode mixture, dead codes come back, assign is pure."""

import pytest
import torch

from caps_rl.models.vq import VectorQuantizer, VQConfig, code_usage, kmeans

DIM = 16
MODES = 64


class Mixture:
    """64 well-separated Gaussian modes in 16-d, drawn uniformly."""

    def __init__(self, seed=0, spread=2.0, sigma=0.05):
        self.g = torch.Generator().manual_seed(seed)
        self.centres = spread * torch.randn(MODES, DIM, generator=self.g)
        self.sigma = sigma

    def sample(self, n, modes=None):
        modes = torch.arange(MODES) if modes is None else torch.as_tensor(modes)
        idx = modes[torch.randint(len(modes), (n,), generator=self.g)]
        return self.centres[idx] + self.sigma * torch.randn(n, DIM, generator=self.g)


def train(vq, mix, steps, batch=256, modes=None):
    vq.train()
    for _ in range(steps):
        vq(mix.sample(batch, modes))


def test_no_collapse_on_64_mode_mixture():
    mix = Mixture(seed=0)
    vq = VectorQuantizer(DIM, VQConfig(n_codes=64, dead_after=50))
    train(vq, mix, steps=150)
    held_out = mix.sample(8192)
    perplexity, used = code_usage(vq.assign(held_out), 64)
    assert used >= 48 and perplexity >= 32, (used, perplexity)
    assert vq.live_codes >= 48
    assert vq.perplexity >= 32


def test_dead_code_restart_revives_unused_codes():
    mix = Mixture(seed=1)
    vq = VectorQuantizer(DIM, VQConfig(n_codes=64, dead_after=10))
    train(vq, mix, steps=5)
    with torch.no_grad():  # banish half of the codebook far from the data: those codes die
        vq.codebook[32:] += 1000.0
        vq.ema_sum[32:] = vq.codebook[32:] * vq.ema_count[32:, None]
    train(vq, mix, steps=2)
    assert vq.live_codes == 64  # not yet dead: within dead_after
    assert code_usage(vq.assign(mix.sample(4096)), 64)[1] <= 32
    train(vq, mix, steps=60)
    assert vq.restarts >= 32
    perplexity, used = code_usage(vq.assign(mix.sample(8192)), 64)
    assert used >= 48 and perplexity >= 32, (used, perplexity)
    assert vq.codebook.abs().max() < 100.0  # every code is back near the data


def test_restart_follows_a_shifted_distribution():
    """Train on 8 modes only: codes idle for dead_after steps are re-seeded on those 8 modes."""
    mix = Mixture(seed=2)
    vq = VectorQuantizer(DIM, VQConfig(n_codes=64, dead_after=5))
    train(vq, mix, steps=3)
    train(vq, mix, steps=40, modes=range(8))
    assert vq.restarts > 0
    near = torch.cdist(vq.codebook, mix.centres[:8]).amin(1) < 0.5
    assert near.sum() >= 48


def test_kmeans_init_from_first_batch():
    mix = Mixture(seed=3)
    vq = VectorQuantizer(DIM, VQConfig(n_codes=64))
    assert not bool(vq.initialized)
    vq.train()
    vq(mix.sample(512))
    assert bool(vq.initialized)
    assert (torch.cdist(vq.codebook, mix.centres).amin(1) < 0.5).sum() >= 56


def test_init_batches_gathers_before_kmeans():
    mix = Mixture(seed=4)
    vq = VectorQuantizer(DIM, VQConfig(n_codes=64, init_batches=3)).train()
    z = mix.sample(32)
    out = vq(z)
    assert torch.equal(out.z_q, z) and not bool(vq.initialized)  # identity while gathering
    vq(mix.sample(32))
    vq(mix.sample(32))
    assert bool(vq.initialized)
    assert (torch.cdist(vq.codebook, mix.centres).amin(1) < 0.5).sum() >= 40


def test_straight_through_and_losses():
    mix = Mixture(seed=5)
    vq = VectorQuantizer(DIM, VQConfig(n_codes=64, beta=0.25)).train()
    vq(mix.sample(256))
    z = mix.sample(64).requires_grad_(True)
    before = vq.codebook.clone()  # the EMA update after quantising moves the codebook
    out = vq(z)
    torch.testing.assert_close(out.z_q, before[out.codes])
    out.z_q.sum().backward(retain_graph=True)
    torch.testing.assert_close(z.grad, torch.ones_like(z))  # straight-through
    z.grad = None
    out.loss.backward()
    assert vq.decoder[0].weight.grad is not None and z.grad.abs().sum() > 0
    expected_commit = 0.25 * torch.nn.functional.mse_loss(z.detach(), before[out.codes])
    torch.testing.assert_close(out.commitment.detach(), expected_commit, rtol=1e-4, atol=1e-6)
    assert out.codes.dtype == torch.int64 and out.codes.shape == (64,)


def test_assign_is_deterministic_and_pure():
    mix = Mixture(seed=6)
    vq = VectorQuantizer(DIM, VQConfig(n_codes=64))
    train(vq, mix, steps=3)
    state = {k: v.clone() for k, v in vq.state_dict().items()}
    z = mix.sample(1000)
    a = vq.assign(z)
    assert torch.equal(a, vq.assign(z))
    assert torch.equal(a[:10], vq.assign(z[:10]))
    vq.eval()
    assert torch.equal(vq(z).codes, a)  # eval forward: same codes, no updates
    for k, v in vq.state_dict().items():
        assert torch.equal(v, state[k]), k


def test_without_ema_the_codebook_loss_trains_the_codebook():
    mix = Mixture(seed=7)
    vq = VectorQuantizer(DIM, VQConfig(n_codes=64, use_ema=False)).train()
    vq(mix.sample(256))
    out = vq(mix.sample(64))
    out.loss.backward()
    assert isinstance(vq.codebook, torch.nn.Parameter)
    assert vq.codebook.grad is not None and vq.codebook.grad.abs().sum() > 0


def test_kmeans_with_fewer_points_than_clusters():
    x = torch.randn(10, 4)
    centres, counts = kmeans(x, 16, iters=5, generator=torch.Generator().manual_seed(0))
    assert centres.shape == (16, 4) and counts.sum() == 16


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"n_codes": 1}, "n_codes"),
        ({"n_codes": 0}, "n_codes"),
        ({"decay": 1.0}, "decay"),
        ({"beta": -0.1}, "beta"),
        ({"dead_after": 0}, "dead_after"),
        ({"use_ema": "yes"}, "use_ema"),
        ({"restart": "oldest"}, "restart"),
        ({"dead_after_samples": -1}, "dead_after_samples"),
    ],
)
def test_config_validation(kwargs, field):
    with pytest.raises(ValueError, match=field):
        VQConfig(**kwargs)


def test_wrong_input_shape():
    vq = VectorQuantizer(DIM)
    with pytest.raises(ValueError, match="16"):
        vq(torch.randn(4, 8))


def test_dead_after_samples_counts_samples_not_steps():
    """A code is dead after dead_after_samples training samples without one: at batch 256 and
    1,000 samples it dies within 4 steps, at batch 8 not within 100 steps (800 samples)."""
    mix = Mixture(seed=3)
    for batch, steps, dies in ((256, 4, True), (8, 100, False)):
        vq = VectorQuantizer(DIM, VQConfig(n_codes=64, dead_after=10_000, dead_after_samples=1000))
        train(vq, mix, steps=1)
        with torch.no_grad():  # banish one code far from the data: no sample is assigned to it
            vq.codebook[0] += 1000.0
            vq.ema_sum[0] = vq.codebook[0] * vq.ema_count[0]
        train(vq, mix, steps=steps, batch=batch)
        assert (vq.restarts > 0) == dies, (batch, vq.restarts)


def test_worst_restart_goes_where_the_codebook_covers_the_data_worst():
    """4 codes die while a few samples of modes no live code covers are recent: "worst" restarts
    them on those modes, "recent" on random recent outputs, mostly of the covered modes."""
    mix = Mixture(seed=4)
    on_uncovered = {}
    for restart in ("recent", "worst"):
        vq = VectorQuantizer(DIM, VQConfig(n_codes=64, dead_after=3, restart=restart, seed=1))
        vq.train()
        vq(mix.sample(4096, range(60)))  # k-means init on 60 of the 64 modes
        with torch.no_grad():
            vq.codebook[:4] += 1000.0  # 4 codes die
            vq.ema_sum[:4] = vq.codebook[:4] * vq.ema_count[:4, None]
        uncovered = torch.cdist(mix.centres, vq.codebook[4:]).amin(1) > 0.5
        assert uncovered.sum() >= 4
        modes = uncovered.nonzero().flatten()
        rare = mix.sample(64, modes)  # a few recent samples of the uncovered modes
        for _ in range(3):
            vq(torch.cat([mix.sample(192, (~uncovered).nonzero().flatten()), rare]))
        assert vq.restarts >= 4
        dist = torch.cdist(vq.codebook[:4], mix.centres[modes]).amin(1)
        on_uncovered[restart] = int((dist < 0.5).sum())
    assert on_uncovered["worst"] == 4 and on_uncovered["recent"] < 4, on_uncovered


def test_residual_quantizer_two_levels():
    """rvq: id = outer * inner + inner id; the inner code quantises what the outer one leaves;
    code_vectors adds the two codes; a trained pair separates 64 modes better than 8 codes."""
    from caps_rl.models.rvq import ResidualQuantizer, RVQConfig

    mix = Mixture(seed=5)
    rvq = ResidualQuantizer(DIM, VQConfig(dead_after=50), RVQConfig(outer=8, inner=8))
    assert rvq.n_codes == 64
    rvq.train()
    for _ in range(150):
        out = rvq(mix.sample(256))
    assert out.codes.max() < 64 and torch.isfinite(out.loss)
    z = mix.sample(2048)
    ids = rvq.assign(z)
    outer = rvq.outer.assign(z)
    assert torch.equal(ids // 8, outer)
    assert torch.equal(ids % 8, rvq.inner.assign(z - rvq.outer.codebook[outer]))
    assert torch.equal(
        rvq.code_vectors(ids), rvq.outer.codebook[outer] + rvq.inner.codebook[ids % 8]
    )
    err = (z - rvq.code_vectors(ids)).pow(2).sum(-1).mean()
    err_outer = (z - rvq.outer.codebook[outer]).pow(2).sum(-1).mean()
    assert err < 0.85 * err_outer  # the inner level refines what the outer one leaves
    assert code_usage(ids, 64)[1] >= 32 and rvq.live_codes >= 32
