"""The evidence channel and the confidence blend: without a prior the output is the matched baseline's."""

from __future__ import annotations

import pytest
import torch

from nmp.model import NMPModel, load_checkpoint, save_checkpoint
from nmp.model.fusion.evidence import blend_logits, next_evidence
from nmp.model.testing import TINY_BEV, tiny_config


def _model(**overrides) -> NMPModel:
    torch.manual_seed(0)
    model = NMPModel(tiny_config("nmp", confidence=True, prior_gate=True, **overrides)).eval()
    # a baseline decoder unlike the model's own, so "equal to the baseline" cannot hold by accident
    for p in model.base_decoder.parameters():
        p.data.normal_(0.0, 0.5)
    return model


def _current(batch: int = 2) -> torch.Tensor:
    return torch.randn(batch, 16, *TINY_BEV.shape, generator=torch.Generator().manual_seed(1))


def test_the_prior_carries_one_evidence_channel_and_the_baseline_none() -> None:
    model = _model()
    assert model.prior_shape == (17, *TINY_BEV.shape) and model.feature_shape == (16, *TINY_BEV.shape)
    assert model.empty_prior(2).shape == (2, 17, *TINY_BEV.shape)
    baseline = NMPModel(tiny_config("baseline", confidence=True))  # reads no prior: nothing to be confident in
    assert baseline.prior_shape == (16, *TINY_BEV.shape) and baseline.base_decoder is None


@torch.no_grad()
def test_without_a_prior_the_output_is_exactly_the_baselines() -> None:
    model, current = _model(), _current()
    out = model.step(current)  # the empty prior
    assert torch.equal(out.logits, model.base_decoder(current))
    assert not torch.allclose(out.logits, model.decode(out.prior_next[:, :16]))  # the own decoder differs


@torch.no_grad()
def test_evidence_grows_with_observations_and_then_the_fusion_speaks() -> None:
    model, current = _model(evidence_step=0.5), _current()
    first = model.step(current)
    assert torch.allclose(first.prior_next[:, 16], torch.full_like(first.prior_next[:, 16], 0.5))
    second = model.step(current, first.prior_next)
    evidence = second.prior_next[:, 16]
    assert (evidence > 0.5).all() and (evidence <= 1.0).all()
    assert not torch.equal(second.logits, model.base_decoder(current))  # a mapped cell: the blend moves


@torch.no_grad()
def test_an_open_gate_sends_every_output_through_the_fusion() -> None:
    model, current = _model(open_gate=True), _current()
    out = model.step(current)
    assert torch.allclose(out.logits, model.decode(out.prior_next[:, :16]))


def test_a_contradicted_cell_loses_its_evidence() -> None:
    evidence = torch.ones(1, 1, 2, 2)
    trust = torch.tensor([[[[1.0, 0.0], [0.5, 1.0]]]])
    assert torch.allclose(next_evidence(evidence, trust, 0.25), torch.tensor([[[[1.0, 0.25], [0.625, 1.0]]]]))


def test_the_blend_keeps_the_baseline_exact_where_the_weight_is_zero() -> None:
    base, fused = torch.randn(1, 3, 8, 8), torch.randn(1, 3, 8, 8)
    weight = torch.zeros(1, 1, 4, 4)
    weight[..., 2:, 2:] = 1.0
    out = blend_logits(base, fused, weight)
    assert torch.equal(out[..., :3, :3], base[..., :3, :3])
    assert torch.allclose(out[..., 5:, 5:], fused[..., 5:, 5:])


def test_the_baseline_decoder_never_trains() -> None:
    model = _model().train()
    assert not model.base_decoder.training
    assert all(not p.requires_grad for p in model.base_decoder.parameters())
    current = _current()
    prior = model.step(current).prior_next.detach()
    model.step(current, prior).logits.sum().backward()
    assert all(p.grad is None for p in model.base_decoder.parameters())
    assert model.fusion.gate.trust.weight.grad is not None  # the trust in the prior is what learns


def test_open_gate_needs_confidence() -> None:
    with pytest.raises(ValueError, match="confidence"):
        tiny_config("nmp", open_gate=True)


def test_a_checkpoint_keeps_the_baseline_decoder(tmp_path) -> None:
    model = _model()
    save_checkpoint(tmp_path / "m.pt", model)
    loaded = load_checkpoint(tmp_path / "m.pt").model
    for a, b in zip(model.base_decoder.state_dict().values(), loaded.base_decoder.state_dict().values()):
        assert torch.equal(a, b)


def test_the_fusions_own_map_is_returned_to_be_trained() -> None:
    model, current = _model(), _current()
    out = model.step(current)
    assert out.own_logits is not None and out.own_logits.shape == out.logits.shape
    assert torch.allclose(out.own_logits, model.decode(out.prior_next[:, :16]))
    assert NMPModel(tiny_config("nmp")).step(current).own_logits is None  # without confidence the output is it
