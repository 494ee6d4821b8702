"""Losses: focal matches torchvision per channel, normalisations, L1 on probabilities, channel weights, errors."""
from __future__ import annotations

import pytest
import torch
from torchvision.ops import sigmoid_focal_loss

from bevbench.config import resolve
from bevbench.errors import BevbenchError
from bevbench.training.losses import FocalLoss, L1Loss, build_loss


def _data(seed=0, shape=(2, 3, 16, 16)):
    g = torch.Generator().manual_seed(seed)
    logits = torch.randn(shape, generator=g)
    target = (torch.rand(shape, generator=g) > 0.8).float()
    return logits, target


def test_focal_positives_normalisation_matches_torchvision():
    logits, target = _data()
    total, per = FocalLoss(alpha=0.25, gamma=2.0, norm="positives")(logits, target)
    for c in range(3):
        ref = sigmoid_focal_loss(logits[:, c], target[:, c], alpha=0.25, gamma=2.0, reduction="sum") / target[:, c].sum()
        assert torch.allclose(per[c], ref, rtol=1e-5)
    assert torch.allclose(total, per.mean())


def test_focal_mean_normalisation_and_empty_channel_is_finite():
    logits, target = _data(1)
    target[:, 1] = 0  # no lane pixels at all in the batch
    _, per_mean = FocalLoss(alpha=0.25, norm="mean")(logits, target)
    ref = sigmoid_focal_loss(logits, target, alpha=0.25, gamma=2.0, reduction="none").mean(dim=(0, 2, 3))
    assert torch.allclose(per_mean, ref, rtol=1e-5)
    _, per_pos = FocalLoss(alpha=0.25, norm="positives")(logits, target)
    assert torch.isfinite(per_pos).all()
    # an empty channel is divided by 1 (its summed loss), not by 0
    ref_lane = sigmoid_focal_loss(logits[:, 1], target[:, 1], alpha=0.25, gamma=2.0, reduction="sum")
    assert torch.allclose(per_pos[1], ref_lane, rtol=1e-5)


def test_focal_positives_weights_sparse_channel_up():
    """Same per-pixel loss pattern; the sparse channel gets the larger per-channel value under 'positives'."""
    logits = torch.zeros(1, 3, 20, 20)
    target = torch.zeros(1, 3, 20, 20)
    target[:, 0, :10] = 1  # road: half the grid
    target[:, 1, :1, :4] = 1  # lane: 4 pixels
    target[:, 2, :10] = 1
    _, per = FocalLoss(norm="positives")(logits, target)
    assert per[1] > 10 * per[0]


def test_l1_on_probabilities():
    logits, target = _data(2)
    total, per = L1Loss()(logits, target)
    ref = (torch.sigmoid(logits) - target).abs().mean(dim=(0, 2, 3))
    assert torch.allclose(per, ref)
    perfect = torch.where(target > 0, 30.0, -30.0)
    assert L1Loss()(perfect, target)[0] < 1e-6


def test_channel_weights_combine_per_channel_losses():
    logits, target = _data(3)
    _, per = L1Loss()(logits, target)
    total, _ = L1Loss(channel_weights=[2.0, 0.0, 1.0])(logits, target)
    assert torch.allclose(total, (2 * per[0] + per[2]) / 3)


def test_gradients_flow():
    logits, target = _data(4)
    logits.requires_grad_(True)
    for loss in (FocalLoss(), L1Loss()):
        logits.grad = None
        loss(logits, target)[0].backward()
        assert logits.grad is not None and logits.grad.abs().sum() > 0


def test_build_loss_from_config_and_errors():
    cfg = resolve("smoke", {"train.loss": "l1"})
    assert isinstance(build_loss(cfg.train), L1Loss)
    cfg = resolve("smoke", {"train.loss": "focal", "train.focal_alpha": 0.5, "train.focal_gamma": 1.0})
    loss = build_loss(cfg.train)
    assert isinstance(loss, FocalLoss) and loss.alpha == 0.5 and loss.gamma == 1.0
    with pytest.raises(BevbenchError, match="unknown loss 'dice'; valid: focal, l1"):
        build_loss(resolve("smoke", {"train.loss": "dice"}).train)
    with pytest.raises(BevbenchError, match="train.channel_weights"):
        build_loss(resolve("smoke", {"train.channel_weights": "1,1"}).train)
    with pytest.raises(BevbenchError, match="train.channel_weights"):
        build_loss(resolve("smoke", {"train.channel_weights": "1,-1,1"}).train)
    with pytest.raises(BevbenchError, match="train.focal_norm"):
        build_loss(resolve("smoke", {"train.focal_norm": "median"}).train)
    with pytest.raises(ValueError):
        L1Loss()(torch.zeros(1, 3, 4, 4), torch.zeros(1, 3, 4, 5))


def test_default_focal_is_the_official_cvt_unweighted_one():
    logits, target = _data(3)
    _, per = build_loss(resolve("paper").train)(logits, target)
    ref = sigmoid_focal_loss(logits, target, alpha=-1.0, gamma=2.0, reduction="none").sum(dim=(0, 2, 3)) / target.sum(dim=(0, 2, 3))
    assert torch.allclose(per, ref, rtol=1e-5)


@pytest.mark.parametrize("loss", ["focal", "l1"])
def test_positive_weights_scale_only_the_positive_pixels(loss):
    logits, target = _data(4)
    cfg = resolve("paper", {"train.loss": loss})
    _, base = build_loss(cfg.train)(logits, target)
    _, weighted = build_loss(resolve("paper", {"train.loss": loss, "train.pos_weights": "1,3,1"}).train)(logits, target)
    assert torch.allclose(weighted[[0, 2]], base[[0, 2]])  # other channels untouched
    # lane: the positives' share counted three times
    if loss == "l1":
        pos_part = base[1] - (torch.sigmoid(logits[:, 1]) * (1 - target[:, 1])).mean()
        assert torch.allclose(weighted[1], base[1] + 2 * pos_part, rtol=1e-5)
    else:
        assert weighted[1] > base[1]
    # L1 optimum moves to a 1 / (1 + w) posterior: a pixel positive one time in three is predicted positive
    if loss == "l1":
        q = torch.linspace(-6, 6, 241)
        y = torch.tensor([1.0, 0.0, 0.0])
        w = torch.tensor([3.0, 1.0, 1.0])
        risk = ((torch.sigmoid(q)[:, None] - y[None]).abs() * w[None]).sum(1)
        assert torch.sigmoid(q[risk.argmin()]) > 0.5
    with pytest.raises(BevbenchError, match="pos_weights"):
        build_loss(resolve("paper", {"train.pos_weights": "1,0,1"}).train)
