"""BatchNorm folding for evaluation: each eval-mode BatchNorm that directly follows a convolution is folded into
that convolution's weight and bias (``torch.nn.utils.fusion.fuse_conv_bn_eval``), so the network runs one op
where it ran two. The result is the same function up to float rounding (the tests compare logits to 1e-4).

Which pairs are folded: a ``Conv2d`` child immediately followed (in registration order) by a ``BatchNorm2d``
child, inside a module whose forward is known to run them in that order: ``nn.Sequential``, timm's
EfficientNet, ``DepthwiseSeparableConv``, ``InvertedResidual``, ``EdgeResidual``, ``ConvBnAct``, and
torchvision's ResNet ``BasicBlock`` / ``Bottleneck``. timm's ``BatchNormAct2d`` (BN, then dropout and
activation) is replaced by ``nn.Sequential(drop, act)`` -- the activation is kept; a plain BatchNorm by
``nn.Identity``. A BatchNorm after anything else (e.g. at the start of a Sequential) is left alone.

Only for inference: the folded model has no BatchNorm statistics to update (:func:`fold_batchnorm` refuses a
model in training mode).
"""
from __future__ import annotations

from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

#: class names of modules whose registered conv -> bn children run in registration order
ORDERED_BLOCKS = frozenset({"EfficientNet", "DepthwiseSeparableConv", "InvertedResidual", "EdgeResidual", "ConvBnAct",
                            "BasicBlock", "Bottleneck"})


def _after_bn(bn: nn.BatchNorm2d) -> nn.Module:
    """What replaces a folded BatchNorm: timm's BatchNormAct2d keeps its dropout and activation."""
    drop, act = getattr(bn, "drop", None), getattr(bn, "act", None)
    parts = [m for m in (drop, act) if m is not None and not isinstance(m, nn.Identity)]
    return nn.Sequential(*parts) if parts else nn.Identity()


def _foldable(parent: nn.Module) -> bool:
    return isinstance(parent, nn.Sequential) or type(parent).__name__ in ORDERED_BLOCKS


def fold_batchnorm(model: nn.Module) -> int:
    """Fold every eval-mode BatchNorm2d that follows a Conv2d into it, in place (module docstring). Returns the
    number of pairs folded. ``model`` must be in eval mode."""
    if model.training:
        raise ValueError("fold_batchnorm needs a model in eval mode (call .eval() first)")
    n = 0
    for parent in list(model.modules()):
        if not _foldable(parent):
            continue
        kids = list(parent.named_children())
        for (conv_name, conv), (bn_name, bn) in zip(kids, kids[1:]):
            if type(conv) is nn.Conv2d or (isinstance(conv, nn.Conv2d) and type(conv).__name__ == "Conv2dSame"):
                if isinstance(bn, nn.BatchNorm2d) and bn.track_running_stats and bn.running_mean is not None:
                    setattr(parent, conv_name, fuse_conv_bn_eval(conv, bn))
                    setattr(parent, bn_name, _after_bn(bn))
                    n += 1
    return n
