"""The shared backbone factory: real truncation, multi-scale taps, local-file weights, never a download."""
from __future__ import annotations

import pytest
import timm
import torch

from bevbench.errors import BevbenchError
from bevbench.models import build_backbone, count_parameters



pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def full_b4():
    torch.manual_seed(0)
    return timm.create_model("efficientnet_b4", pretrained=False)


def test_truncation_removes_unused_blocks(full_b4):
    bb = build_backbone("efficientnet_b4", out_indices=(2, 4))
    full = count_parameters(full_b4)
    assert full > 19_000_000
    assert count_parameters(bb) < 0.1 * full  # 1.33 M of 19.3 M
    assert len(bb.model.blocks) == 4  # blocks[4:] (160, 272, 448 ch) are gone, not just unused
    assert isinstance(bb.model.conv_head, torch.nn.Identity) and isinstance(bb.model.bn2, torch.nn.Identity)
    assert not any(n.startswith(("classifier", "conv_head")) for n, _ in bb.model.named_parameters())


def test_multiscale_outputs_match_declared_channels_and_strides():
    bb = build_backbone("efficientnet_b4", out_indices=(4, 2)).eval()  # order-insensitive, shallow first
    assert bb.channels == [32, 112] and bb.reductions == [4, 16]
    with torch.no_grad():
        feats = bb(torch.randn(2, 3, 64, 112))
    assert [tuple(f.shape) for f in feats] == [(2, 32, 16, 28), (2, 112, 4, 7)]
    unet = build_backbone("efficientnet_b4", in_chans=13, out_indices=(1, 2, 3, 5, 7))
    assert unet.channels == [24, 32, 56, 160, 448] and unet.reductions == [2, 4, 8, 16, 32]
    assert unet.model.conv_stem.in_channels == 13


def test_pretrained_from_local_file_only(tmp_path, full_b4, monkeypatch):
    path = tmp_path / "b4.pth"
    torch.save(full_b4.state_dict(), path)

    def no_download(*args, **kwargs):
        raise AssertionError("tried to download weights")

    import timm.models._builder as builder

    for name in ("download_cached_file", "load_state_dict_from_url", "load_state_dict_from_hf"):
        if hasattr(builder, name):
            monkeypatch.setattr(builder, name, no_download)
    bb = build_backbone("efficientnet_b4", pretrained_file=str(path), out_indices=(2, 4))
    ref = full_b4.state_dict()
    own = bb.model.state_dict()
    assert own.keys() <= ref.keys()
    for key in ("conv_stem.weight", "blocks.1.0.conv_pw.weight", "blocks.3.5.bn3.running_mean"):
        assert torch.equal(own[key], ref[key]), key
    fresh = build_backbone("efficientnet_b4", out_indices=(2, 4))  # default: random init, differs
    assert not torch.equal(fresh.model.state_dict()["conv_stem.weight"], ref["conv_stem.weight"])
    # extra input channels (UNet): timm adapts the pretrained stem instead of failing
    wide = build_backbone("efficientnet_b4", pretrained_file=str(path), in_chans=7, out_indices=(1, 2))
    assert wide.model.conv_stem.weight.shape[1] == 7
    assert torch.equal(wide.model.state_dict()["blocks.1.0.conv_pw.weight"], ref["blocks.1.0.conv_pw.weight"])


def test_missing_or_bad_weights_file_is_a_user_error(tmp_path):
    missing = tmp_path / "nope.pth"
    with pytest.raises(BevbenchError, match="model.pretrained_file") as exc:
        build_backbone("efficientnet_b4", pretrained_file=str(missing))
    assert str(missing) in str(exc.value)
    bad = tmp_path / "bad.pth"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(BevbenchError, match="model.pretrained_file"):
        build_backbone("efficientnet_b4", pretrained_file=str(bad))


def test_bad_names_and_taps():
    with pytest.raises(BevbenchError, match="model.backbone"):
        build_backbone("efficientnet_b99")
    with pytest.raises(BevbenchError, match="out of range"):
        build_backbone("efficientnet_b4", out_indices=(2, 9))


def test_pretrained_path_and_old_keyword_agree(tmp_path, full_b4):
    """``pretrained=PATH`` and the older ``pretrained_file=PATH`` load the same; errors name their own field."""
    from bevbench.models.backbone import build_backbone  # the models-level wrapper takes pretrained_file only

    path = tmp_path / "b4.pth"
    torch.save(full_b4.state_dict(), path)
    new = build_backbone("efficientnet_b4", pretrained=str(path), out_indices=(2, 4))
    old = build_backbone("efficientnet_b4", pretrained_file=str(path), out_indices=(2, 4))
    assert new.weights == old.weights and new.weights.source == f"file:{path.resolve()}"
    assert torch.equal(new.model.conv_stem.weight, old.model.conv_stem.weight)
    assert build_backbone("efficientnet_b4").weights.source == "none"
    with pytest.raises(BevbenchError, match="model.pretrained:"):
        build_backbone("efficientnet_b4", pretrained=str(tmp_path / "nope.pth"))
