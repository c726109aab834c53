from __future__ import annotations

import pytest
import torch

from nmp.contract.geometry import BevSpec
from nmp.model import PRESETS, NMPConfig, NMPModel
from nmp.model.testing import TINY_BEV, TINY_ORIGINAL_SIZE, tiny_config

ABLATIONS = ["baseline", "moving_average", "c2p", "c2p_pe", "gru", "c2p_gru", "nmp"]


def _random_prior(model: NMPModel, batch_size: int = 2) -> torch.Tensor:
    return torch.rand(batch_size, *model.prior_shape) * 2 - 1  # a second traversal: non-empty prior


@pytest.mark.parametrize("preset", ABLATIONS)
def test_forward_shapes_and_finite(frame, preset: str) -> None:
    model = NMPModel(tiny_config(preset))
    out = model(*frame, _random_prior(model), image_size=TINY_ORIGINAL_SIZE)
    h, w = TINY_BEV.shape
    assert out.logits.shape == (2, 3, 2 * h, 2 * w)
    assert out.prior_next.shape == out.current.shape == (2, 16, h, w)
    assert (out.update_gate is not None) == (preset in ("gru", "c2p_gru", "nmp"))
    for t in (out.logits, out.prior_next, out.current):
        assert torch.isfinite(t).all()


def test_gt_scale_sets_the_decoder_output_grid(frame) -> None:
    coarse = BevSpec(TINY_BEV.x_range, TINY_BEV.y_range, 2 * TINY_BEV.resolution_m)
    model = NMPModel(tiny_config("nmp", bev=coarse, gt_scale=4, encoder_kwargs={"image_channels": 8, "lift_scale": 2}))
    assert model.config.gt_bev == TINY_BEV.scaled(2)  # 0.6 m × 4 = the same 0.15 m raster
    out = model(*frame, _random_prior(model), image_size=TINY_ORIGINAL_SIZE)
    assert out.logits.shape == (2, 3, *TINY_BEV.scaled(2).shape)
    assert out.prior_next.shape[-2:] == coarse.shape


@pytest.mark.parametrize("preset", ABLATIONS)
def test_every_parameter_gets_a_gradient(frame, preset: str) -> None:
    model = NMPModel(tiny_config(preset)).train()
    out = model(*frame, _random_prior(model), image_size=TINY_ORIGINAL_SIZE)
    out.logits.mean().backward()
    missing = [name for name, p in model.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not missing


def test_fusion_parts_switch_off(frame) -> None:
    def names(preset: str) -> set[str]:
        return {n.split(".")[0] for n, _ in NMPModel(tiny_config(preset)).fusion.named_parameters()}

    assert names("baseline") == set()
    assert names("moving_average") == set()
    assert names("gru") == {"gru"}
    assert names("c2p") == {"c2p"}
    assert names("nmp") == {"pe_current", "pe_prior", "c2p", "gru"}


def test_baseline_ignores_the_prior_and_decodes_the_current_features(frame) -> None:
    model = NMPModel(tiny_config("baseline")).eval()
    with torch.no_grad():
        empty = model(*frame, image_size=TINY_ORIGINAL_SIZE)
        full = model(*frame, _random_prior(model), image_size=TINY_ORIGINAL_SIZE)
        torch.testing.assert_close(empty.logits, full.logits)
        torch.testing.assert_close(full.prior_next, full.current)
        torch.testing.assert_close(full.logits, model.decode(full.current))
    assert not model.config.uses_prior


@pytest.mark.parametrize("preset", ["moving_average", "gru", "c2p", "nmp"])
def test_nmp_uses_the_prior_and_decodes_p_t(frame, preset: str) -> None:
    model = NMPModel(tiny_config(preset)).eval()
    with torch.no_grad():
        empty = model(*frame, image_size=TINY_ORIGINAL_SIZE)
        full = model(*frame, _random_prior(model), image_size=TINY_ORIGINAL_SIZE)
        assert not torch.allclose(empty.logits, full.logits)
        torch.testing.assert_close(full.logits, model.decode(full.prior_next))
    assert model.config.uses_prior


def test_stages_compose_to_forward(frame) -> None:
    model = NMPModel(tiny_config("nmp")).eval()
    prior = _random_prior(model)
    with torch.no_grad():
        out = model(*frame, prior, image_size=TINY_ORIGINAL_SIZE)
        current = model.encode(*frame, image_size=TINY_ORIGINAL_SIZE)
        fused = model.fuse(current, prior)
        torch.testing.assert_close(model.decode(fused.prior_next), out.logits)
    assert fused.prior_next.abs().max() <= 1.0  # GRU state from a prior in [-1, 1]: float16-safe


def test_freeze_base_encoder_stops_its_gradients_and_statistics(frame) -> None:
    model = NMPModel(tiny_config("nmp"))
    model.freeze_base_encoder()
    model.train()
    assert model.base_encoder_frozen and not model.encoder.training and model.decoder.training
    bn = next(m for m in model.encoder.modules() if isinstance(m, torch.nn.BatchNorm2d))
    stats = bn.running_mean.clone()
    out = model(*frame, _random_prior(model), image_size=TINY_ORIGINAL_SIZE)
    out.logits.mean().backward()
    torch.testing.assert_close(bn.running_mean, stats)
    for name, p in model.named_parameters():
        frozen = name.startswith("encoder.")
        assert (p.grad is None) == frozen, name
        assert p.requires_grad != frozen, name


def test_bad_inputs_are_named(frame) -> None:
    model = NMPModel(tiny_config("nmp"))
    images, intrinsics, sensor2ego = frame
    with pytest.raises(ValueError, match="intrinsics"):
        model.encode(images, intrinsics[:, :5], sensor2ego)
    with pytest.raises(ValueError, match="prior"):
        model.fuse(torch.zeros(1, *model.prior_shape), torch.zeros(1, 8, *TINY_BEV.shape))


def test_config_validation_and_json_round_trip() -> None:
    config = tiny_config("nmp", ma_alpha=0.3)
    assert NMPConfig.model_validate_json(config.model_dump_json()) == config
    assert NMPConfig() == NMPConfig.preset("nmp")
    assert set(ABLATIONS) <= set(PRESETS)
    with pytest.raises(ValueError, match="use_pe"):
        NMPConfig(use_pe=True, use_c2p=False, fusion="moving_average")
    with pytest.raises(ValueError, match="unknown encoder"):
        NMPConfig(encoder="nope")
    with pytest.raises(ValueError, match="divisible"):
        NMPConfig(c2p_dim=60, c2p_heads=8)
    with pytest.raises(ValueError, match="unknown preset"):
        NMPConfig.preset("nope")


def test_window_padding_in_the_full_model(frame) -> None:
    model = NMPModel(tiny_config("nmp", c2p_window=7))  # 20×40 is not a multiple of 7
    out = model(*frame, _random_prior(model), image_size=TINY_ORIGINAL_SIZE)
    assert torch.isfinite(out.logits).all()


@pytest.mark.parametrize("preset", ["gru", "c2p", "nmp"])
def test_empty_state_replaces_exactly_the_empty_cells(frame, preset: str) -> None:
    """An empty cell reads as the learned vector ``e``; a mapped cell reads as itself."""
    with_e = NMPModel(tiny_config(preset, empty_state=True)).eval()
    without = NMPModel(tiny_config(preset)).eval()
    without.load_state_dict({k: v for k, v in with_e.state_dict().items() if k != "fusion.empty"}, strict=True)
    with torch.no_grad():
        with_e.fusion.empty.normal_(0, 0.3)
        current = with_e.encode(*frame, image_size=TINY_ORIGINAL_SIZE)
        prior = _random_prior(with_e)
        prior[..., :, : prior.shape[-1] // 2] = 0  # the rear half never mapped
        expected = torch.where((prior == 0).all(dim=1, keepdim=True), with_e.fusion.empty, prior)
        torch.testing.assert_close(with_e.fuse(current, prior).prior_next, without.fuse(current, expected).prior_next)


def test_empty_state_learns_from_a_partly_empty_prior(frame) -> None:
    model = NMPModel(tiny_config("nmp", empty_state=True)).train()
    prior = _random_prior(model)
    prior[..., : prior.shape[-2] // 2, :] = 0
    model(*frame, prior, image_size=TINY_ORIGINAL_SIZE).logits.mean().backward()
    assert model.fusion.empty.grad is not None and model.fusion.empty.grad.abs().sum() > 0


def test_baseline_has_no_empty_state_even_when_asked() -> None:
    assert NMPModel(tiny_config("baseline", empty_state=True)).fusion.empty is None
