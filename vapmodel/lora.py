"""LoRA adaptation of the pretrained backbones inside a model, with peft.

:func:`apply_lora` finds every :class:`~vapmodel.backbones.base.Backbone` in a model and
wraps what its ``lora_targets`` name with peft LoRA layers of the backbone's rank and
alpha (or the given overrides). A target is a regular expression matched at the start of
module names relative to the backbone (``re.match``: "resnet.layer3" matches that block
and everything in it); a matched Linear, Conv1d/2d/3d, Embedding or
``nn.MultiheadAttention`` is adapted itself, any other matched module (a block, a
Sequential) through all such layers inside it, and a layer inside an adapted one (the
``out_proj`` of an attention) is never adapted separately. The rest of each backbone is frozen except
the modules it lists in ``new_modules`` (layers added around pretrained parts, trainable by
design); every layer outside the backbones keeps its ``requires_grad`` (peft alone would
freeze them too, the defect of the MM-VAP reference release). LoRA convolutions added to a
causal convolution (:mod:`vapmodel.backbones.causal`) are causal like it. :func:`merge_lora` folds the adapters back into plain
weights; :func:`trainable_report` tabulates trainable parameters per module.

For ``nn.MultiheadAttention`` target the whole module (peft >= 0.22 adapts its in- and
out-projections by merging them around each call; it applies no LoRA dropout there); its
``out_proj`` alone would be a no-op, because the attention reads that weight directly.
"""

from __future__ import annotations

import re
import warnings
from collections import OrderedDict

from peft import LoraConfig, inject_adapter_in_model
from peft.tuners.tuners_utils import BaseTunerLayer
from torch import nn

from vapmodel.backbones.base import Backbone
from vapmodel.backbones.causal import CausalConvMixin

# The layer types peft's LoRA can wrap.
ADAPTABLE = (nn.Linear, nn.Conv1d, nn.Conv2d, nn.Conv3d, nn.Embedding, nn.MultiheadAttention)

__all__ = ["apply_lora", "find_backbones", "lora_target_names", "merge_lora", "trainable_report"]


def find_backbones(model: nn.Module) -> dict[str, Backbone]:
    """Outermost Backbone sub-modules of ``model`` by name ("" when the model is one)."""
    found: dict[str, Backbone] = {}
    for name, module in model.named_modules():
        if isinstance(module, Backbone) and not any(_is_under(name, outer) for outer in found):
            found[name] = module
    return found


def lora_target_names(
    model: nn.Module, targets: tuple[str, ...] | None = None
) -> dict[str, tuple[str, Backbone]]:
    """Full module names to adapt → (owning backbone's name, backbone).

    ``targets`` overrides every backbone's ``lora_targets`` patterns.
    """
    names: dict[str, tuple[str, Backbone]] = {}
    for prefix, backbone in find_backbones(model).items():
        patterns = targets if targets is not None else backbone.lora_targets
        if not patterns:
            raise ValueError(f"backbone {type(backbone).__name__} ({prefix or 'root'}) names no LoRA targets")
        matched = {
            pattern: [name for name, _ in backbone.named_modules() if name and re.match(pattern, name)]
            for pattern in patterns
        }
        if not any(matched.values()):
            raise ValueError(f"no module of {type(backbone).__name__} matches the LoRA targets {patterns}")
        for pattern in (pattern for pattern, found in matched.items() if not found):
            warnings.warn(f"LoRA target {pattern!r} matches no module of {type(backbone).__name__}", stacklevel=2)
        layers = {layer for found in matched.values() for name in found
                  for layer in _adaptable_layers(backbone.get_submodule(name), name)}
        for layer in sorted(layers):
            if not any(_is_under(layer, other) for other in layers if other != layer):
                names[_join(prefix, layer)] = (prefix, backbone)
    return names


def apply_lora(
    model: nn.Module,
    *,
    r: int | None = None,
    alpha: int | None = None,
    dropout: float = 0.0,
    targets: tuple[str, ...] | None = None,
    report: bool = True,
) -> nn.Module:
    """Add LoRA adapters to every backbone of ``model`` in place and return ``model``.

    ``r``/``alpha`` default to each backbone's ``lora_r``/``lora_alpha`` (paper: TalkNet
    16/16, Whisper-Flamingo 32/64). Backbone weights are frozen except the adapters and
    the backbone's ``new_modules``; parameters outside backbones keep their
    ``requires_grad``. Prints
    :func:`trainable_report` unless ``report=False``.
    """
    names = lora_target_names(model, targets)
    if not names:
        raise ValueError("the model contains no Backbone to adapt")
    ranks = {name: r if r is not None else backbone.lora_r for name, (_, backbone) in names.items()}
    alphas = {name: alpha if alpha is not None else backbone.lora_alpha
              for name, (_, backbone) in names.items()}
    outside = {n: p.requires_grad for n, p in model.named_parameters()
               if not any(_is_under(n, prefix) for prefix in find_backbones(model))}
    first = next(iter(names))
    config = LoraConfig(
        r=ranks[first],
        lora_alpha=alphas[first],
        lora_dropout=dropout,
        target_modules=list(names),
        rank_pattern={re.escape(name): rank for name, rank in ranks.items()},
        alpha_pattern={re.escape(name): value for name, value in alphas.items()},
    )
    inject_adapter_in_model(config, model)
    _make_adapters_causal(model)
    for name, parameter in model.named_parameters():
        if name in outside:
            parameter.requires_grad_(outside[name])
    for prefix, backbone in find_backbones(model).items():
        for new in getattr(backbone, "new_modules", ()):
            model.get_submodule(_join(prefix, new)).requires_grad_(True)
    if report:
        print(trainable_report(model))
    return model


def merge_lora(model: nn.Module) -> nn.Module:
    """Fold every LoRA adapter into its base weights and remove the peft wrappers, in place.

    The merged weights stay frozen like the base weights they replace.
    """
    wrapped = [name for name, module in model.named_modules() if isinstance(module, BaseTunerLayer)]
    outermost = [name for name in wrapped if not any(_is_under(name, other) for other in wrapped if other != name)]
    for name in outermost:
        parent_name, _, child = name.rpartition(".")
        parent = model.get_submodule(parent_name)
        layer = getattr(parent, child)
        if hasattr(layer, "unload_and_optionally_merge_module"):  # nn.MultiheadAttention
            base = layer.unload_and_optionally_merge_module(merge=True, safe_merge=True, adapter_names=None)
        else:
            layer.merge(safe_merge=True)
            base = layer.get_base_layer()
        base.requires_grad_(False)
        setattr(parent, child, base)
    if hasattr(model, "peft_config"):
        del model.peft_config
    return model


def trainable_report(model: nn.Module, depth: int = 2) -> str:
    """Table of trainable / total parameters per module (names cut to ``depth`` levels)."""
    groups: OrderedDict[str, list[int]] = OrderedDict()
    for name, parameter in model.named_parameters():
        parts = name.split(".")
        key = ".".join(parts[: min(depth, len(parts) - 1)]) or "(root)"
        counts = groups.setdefault(key, [0, 0])
        counts[0] += parameter.numel() if parameter.requires_grad else 0
        counts[1] += parameter.numel()
    lora = sum(p.numel() for n, p in model.named_parameters() if "lora_" in n)
    width = max([len(key) for key in groups] + [6])
    lines = [f"{'module':<{width}}  {'trainable':>12}  {'total':>12}"]
    lines += [f"{key:<{width}}  {done:>12,}  {total:>12,}" for key, (done, total) in groups.items()]
    trainable = sum(done for done, _ in groups.values())
    total = sum(total for _, total in groups.values())
    lines.append(f"{'all':<{width}}  {trainable:>12,}  {total:>12,}  "
                 f"({100.0 * trainable / max(total, 1):.2f}% trainable, {lora:,} in LoRA adapters)")
    return "\n".join(lines)


def _adaptable_layers(module: nn.Module, name: str) -> list[str]:
    """``name`` itself if peft can wrap the module, else the wrappable layers inside it."""
    if isinstance(module, ADAPTABLE):
        return [name]
    layers: list[str] = []
    for child_name, child in module.named_children():
        layers += _adaptable_layers(child, f"{name}.{child_name}")
    return layers


def _make_adapters_causal(model: nn.Module) -> None:
    """Give the LoRA convolutions of causal convolutions the same causal padding.

    peft builds ``lora_A``/``lora_B`` with ``type(base_layer)`` and default arguments, so
    their ``causal`` flag and time axis must be copied from the layer they adapt.
    """
    for module in model.modules():
        if isinstance(module, BaseTunerLayer) and isinstance(module.get_base_layer(), CausalConvMixin):
            base = module.get_base_layer()
            for adapters in (module.lora_A, module.lora_B):
                for conv in adapters.values():
                    conv.causal, conv.time_dim = base.causal, base.time_dim


def _join(prefix: str, name: str) -> str:
    return f"{prefix}.{name}" if prefix else name


def _is_under(name: str, prefix: str) -> bool:
    """Whether ``name`` is ``prefix`` or inside it ("" contains everything)."""
    return prefix == "" or name == prefix or name.startswith(prefix + ".")
