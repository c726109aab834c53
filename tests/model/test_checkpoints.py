from __future__ import annotations

from pathlib import Path

import pytest
import torch

from nmp.model import (
    CheckpointError,
    CheckpointMeta,
    NMPConfig,
    NMPModel,
    default_model,
    load_checkpoint,
    model_digest,
    save_checkpoint,
)
from nmp.model.checkpoints import DEFAULT_CHECKPOINT
from nmp.model.testing import TINY_ORIGINAL_SIZE, tiny_config


def test_round_trip_gives_identical_outputs(tmp_path: Path, frame) -> None:
    model = NMPModel(tiny_config("nmp")).eval()
    with torch.no_grad():  # make the running statistics non-trivial so buffers are checked too
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.1, 0.1)
    meta = CheckpointMeta(trained=True, description="unit test", extra={"steps": 3})
    path = save_checkpoint(tmp_path / "ckpt" / "nmp.pt", model, meta=meta)
    loaded, config, loaded_meta = load_checkpoint(path)
    assert config == model.config and loaded_meta == meta and not loaded.training
    original, restored = model.state_dict(), loaded.state_dict()
    assert original.keys() == restored.keys()
    assert all(torch.equal(original[k], restored[k]) for k in original)  # bit-identical weights and buffers
    prior = torch.rand(2, *model.prior_shape) * 2 - 1
    with torch.no_grad():
        a = model(*frame, prior, image_size=TINY_ORIGINAL_SIZE)
        b = loaded(*frame, prior, image_size=TINY_ORIGINAL_SIZE)
    # Same weights, same inputs; CPU kernels may still sum in another order under load (seen once in ~8 runs).
    for x, y in zip(a, b, strict=True):
        torch.testing.assert_close(x, y, rtol=1e-5, atol=1e-6)
    assert not list(tmp_path.glob("ckpt/.*"))  # no temp file left behind


def test_loading_is_strict(tmp_path: Path) -> None:
    path = save_checkpoint(tmp_path / "a.pt", NMPModel(tiny_config("gru")))
    payload = torch.load(path, weights_only=True)
    payload["state_dict"].pop(next(iter(payload["state_dict"])))
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match="do not match"):
        load_checkpoint(path)


def test_foreign_files_are_rejected(tmp_path: Path) -> None:
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="junk.pt"):
        load_checkpoint(junk)
    torch.save({"weights": torch.zeros(1)}, junk)
    with pytest.raises(CheckpointError, match="not an NMP checkpoint"):
        load_checkpoint(junk)


def test_save_rejects_a_config_that_does_not_match_the_model(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="config"):
        save_checkpoint(tmp_path / "a.pt", NMPModel(tiny_config("gru")), tiny_config("nmp"))


def test_default_model_without_a_checkpoint_is_seeded_and_untrained(tmp_path: Path) -> None:
    rng = torch.get_rng_state()
    first = default_model(path=tmp_path / "missing.pt")
    second = default_model(path=tmp_path / "missing.pt")
    assert torch.equal(torch.get_rng_state(), rng)  # the global RNG is left alone
    assert not first.meta.trained and "untrained" in first.meta.description
    assert first.config == first.model.config and not first.model.training
    for (name, p), q in zip(first.model.state_dict().items(), second.model.state_dict().values(), strict=True):
        assert torch.equal(p, q), name


def test_default_model_loads_the_checkpoint_when_present(tmp_path: Path) -> None:
    path = save_checkpoint(tmp_path / "nmp.pt", NMPModel(tiny_config("nmp")), meta=CheckpointMeta(trained=True))
    loaded = default_model(path=path)
    assert loaded.meta.trained and loaded.config == tiny_config("nmp")


def test_default_location_is_inside_the_package() -> None:
    assert DEFAULT_CHECKPOINT.parent.name == "checkpoints" and DEFAULT_CHECKPOINT.parent.parent.name == "model"


def test_model_digest_follows_the_weights_and_the_config(tmp_path: Path) -> None:
    model = NMPModel(tiny_config("nmp"))
    digest = model_digest(model)
    assert digest.startswith("nmp-") and len(digest) == 20
    assert model_digest(load_checkpoint(save_checkpoint(tmp_path / "m.pt", model)).model) == digest
    with torch.no_grad():
        next(model.parameters()).add_(1e-3)
    assert model_digest(model) != digest
    assert model_digest(NMPModel(tiny_config("gru"))) != model_digest(NMPModel(tiny_config("nmp")))


def test_a_new_config_field_at_its_default_keeps_the_model_identity() -> None:
    class Later(NMPConfig):  # a later release's config: one more field, at a default that changes nothing
        future_switch: bool = False

    model = NMPModel(tiny_config("nmp"))
    later = NMPModel(Later(**tiny_config("nmp").model_dump()))
    later.load_state_dict(model.state_dict())
    assert model_digest(later) == model_digest(model)
