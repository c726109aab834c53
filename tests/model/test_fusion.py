from __future__ import annotations

import pytest
import torch

from nmp.model.fusion import C2PAttention, ConvGRU, MovingAverageFusion, PositionalEmbedding, PriorFusion, PriorGate


def _assert_all_parameters_have_gradients(module: torch.nn.Module) -> None:
    for name, p in module.named_parameters():
        assert p.grad is not None, f"{name} got no gradient"
        assert torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, f"{name} has a zero or non-finite gradient"


def test_positional_embedding_shape_and_gradient() -> None:
    pe = PositionalEmbedding(channels=4, height=5, width=6)
    assert pe().shape == (1, 4, 5, 6)
    pe().sum().backward()
    _assert_all_parameters_have_gradients(pe)


@pytest.mark.parametrize("hw", [(20, 40), (13, 17)])  # divisible, and padded
def test_c2p_shape_and_gradients(hw: tuple[int, int]) -> None:
    attn = C2PAttention(channels=16, dim=16, num_heads=8, window=10)
    current, prior = torch.randn(2, 16, *hw), torch.randn(2, 16, *hw)
    pos_c, pos_p = torch.randn(1, 16, *hw), torch.randn(1, 16, *hw)
    out = attn(current, prior, pos_current=pos_c, pos_prior=pos_p)
    assert out.shape == current.shape and torch.isfinite(out).all()
    out.square().mean().backward()
    _assert_all_parameters_have_gradients(attn)


@pytest.mark.parametrize("hw", [(20, 40), (13, 17)])
def test_c2p_mixes_only_within_a_window(hw: tuple[int, int]) -> None:
    attn = C2PAttention(channels=8, dim=16, num_heads=8, window=10).eval()
    current, prior = torch.randn(1, 8, *hw), torch.randn(1, 8, *hw)
    perturbed = prior.clone()
    perturbed[..., 10:20, 10:20] += 5 * torch.randn_like(perturbed[..., 10:20, 10:20])  # window (1, 1), maybe partial
    with torch.no_grad():
        delta = (attn(current, perturbed) - attn(current, prior)).abs().amax(dim=1)[0]
    inside = torch.zeros(hw, dtype=torch.bool)
    inside[10:20, 10:20] = True
    assert delta[inside].min() > 0
    assert delta[~inside].max() == 0


def test_c2p_rejects_heads_that_do_not_divide_dim() -> None:
    with pytest.raises(ValueError, match="divisible"):
        C2PAttention(channels=8, dim=12, num_heads=8)


def test_convgru_shapes_bounds_and_gradients() -> None:
    gru = ConvGRU(channels=8)
    x, h = torch.randn(2, 8, 6, 7), torch.rand(2, 8, 6, 7) * 2 - 1
    out = gru(x, h, pos_x=torch.randn(1, 8, 6, 7), pos_h=torch.randn(1, 8, 6, 7))
    assert out.hidden.shape == h.shape and out.update_gate.shape == h.shape
    assert ((out.update_gate > 0) & (out.update_gate < 1)).all()
    (out.hidden.sum() + out.update_gate.sum()).backward()
    _assert_all_parameters_have_gradients(gru)


def test_convgru_keeps_a_bounded_prior_bounded() -> None:
    gru = ConvGRU(channels=8)
    h = torch.zeros(1, 8, 6, 7)  # empty prior
    with torch.no_grad():
        for _ in range(5):  # large, unbounded observations
            h = gru(100 * torch.randn(1, 8, 6, 7), h).hidden
    assert h.abs().max() <= 1.0  # convex blend of a bounded prior and a tanh candidate


@pytest.mark.parametrize("bias,keeps_prior", [(-30.0, True), (30.0, False)])
def test_convgru_update_gate_chooses_prior_or_candidate(bias: float, keeps_prior: bool) -> None:
    gru = ConvGRU(channels=4)
    with torch.no_grad():
        gru.conv_z.weight.zero_()
        gru.conv_z.bias.fill_(bias)  # z ≈ 0 (keep) or z ≈ 1 (replace)
    x, h = torch.randn(1, 4, 5, 5), torch.rand(1, 4, 5, 5) * 2 - 1
    with torch.no_grad():
        out = gru(x, h)
        r = torch.sigmoid(gru.conv_r(torch.cat([h, x], dim=1)))
        candidate = torch.tanh(gru.conv_h(torch.cat([r * h, x], dim=1)))
    torch.testing.assert_close(out.hidden, h if keeps_prior else candidate)


def test_moving_average_blends_and_takes_current_where_prior_is_empty() -> None:
    ma = MovingAverageFusion(alpha=0.25)
    current, prior = torch.randn(1, 3, 4, 4), torch.randn(1, 3, 4, 4)
    prior[..., 0, :] = 0  # never-written cells
    out = ma(current, prior)
    torch.testing.assert_close(out[..., 1:, :], 0.25 * current[..., 1:, :] + 0.75 * prior[..., 1:, :])
    torch.testing.assert_close(out[..., 0, :], current[..., 0, :])
    with pytest.raises(ValueError):
        MovingAverageFusion(alpha=0.0)


def test_prior_fusion_with_everything_off_is_the_identity() -> None:
    fusion = PriorFusion(channels=4, height=10, width=10, use_pe=False, use_c2p=False, update="none")
    assert not list(fusion.parameters())
    current = torch.randn(1, 4, 10, 10)
    out = fusion(current, torch.randn(1, 4, 10, 10))
    assert out.update_gate is None
    torch.testing.assert_close(out.prior_next, current)
    torch.testing.assert_close(out.refined, current)


def test_prior_fusion_rejects_unused_positional_embeddings_and_bad_priors() -> None:
    with pytest.raises(ValueError, match="use_pe"):
        PriorFusion(channels=4, height=10, width=10, use_pe=True, use_c2p=False, update="moving_average")
    fusion = PriorFusion(channels=4, height=10, width=10)
    with pytest.raises(ValueError, match="shape"):
        fusion(torch.zeros(1, 4, 10, 10), torch.zeros(1, 4, 10, 9))


def test_separable_convgru_is_bounded_cheaper_and_trains() -> None:
    full, separable = ConvGRU(channels=16), ConvGRU(channels=16, separable=True)
    count = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    assert count(separable) < count(full) / 4
    x, h = 100 * torch.randn(2, 16, 6, 7), torch.rand(2, 16, 6, 7) * 2 - 1
    out = separable(x, h, pos_x=torch.randn(1, 16, 6, 7), pos_h=torch.randn(1, 16, 6, 7))
    assert out.hidden.shape == h.shape and out.hidden.abs().max() <= 1.0
    (out.hidden.sum() + out.update_gate.sum()).backward()
    _assert_all_parameters_have_gradients(separable)


def test_prior_gate_starts_trusting_and_sets_distrusted_cells_to_the_no_prior_state() -> None:
    kwargs = {"channels": 4, "height": 10, "width": 10, "use_pe": False, "use_c2p": False, "update": "gru"}
    gated = PriorFusion(**kwargs, empty_state=True, prior_gate=True)
    plain = PriorFusion(**kwargs, empty_state=True)
    with torch.no_grad():
        gated.empty.normal_()  # a learned "no prior" state, shared by both
    plain.load_state_dict({k: v for k, v in gated.state_dict().items() if not k.startswith("gate.")}, strict=True)
    current, prior = torch.randn(2, 4, 10, 10), torch.randn(2, 4, 10, 10)
    out = gated(current, prior)
    assert out.trust.shape == (2, 1, 10, 10)
    torch.testing.assert_close(out.trust, torch.full_like(out.trust, torch.sigmoid(torch.tensor(3.0)).item()))
    assert plain(current, prior).trust is None
    with torch.no_grad():
        gated.gate.trust.bias.fill_(-1e4)  # trust nothing: every cell reads as "no prior here"
        out = gated(current, prior)
        torch.testing.assert_close(out.prior_next, plain(current, torch.zeros_like(prior)).prior_next)
        gated.gate.trust.bias.fill_(1e4)  # trust everything: the paper's fusion
        torch.testing.assert_close(gated(current, prior).prior_next, plain(current, prior).prior_next)


def test_prior_gate_learns_to_distrust_a_prior_that_disagrees() -> None:
    """Trained where the map disagrees with the road, the gate's trust falls there and stays where they agree."""
    torch.manual_seed(0)
    gate = PriorGate(channels=4)
    optimiser = torch.optim.Adam(gate.parameters(), lr=1e-2)
    for _ in range(200):
        current = torch.randn(8, 4, 6, 6)
        stale = torch.rand(8, 1, 6, 6) < 0.5
        prior = torch.where(stale, torch.randn(8, 4, 6, 6), current)
        loss = torch.nn.functional.binary_cross_entropy(gate(current, prior), (~stale).float())
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    current = torch.randn(1, 4, 6, 6)
    assert gate(current, current).mean() > 0.8
    assert gate(current, torch.randn(1, 4, 6, 6)).mean() < 0.4
    baseline = PriorFusion(channels=4, height=10, width=10, use_pe=False, use_c2p=False, update="none", prior_gate=True)
    assert baseline.gate is None and not list(baseline.parameters())  # nothing reads the prior: no gate
