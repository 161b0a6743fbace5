"""Segmentation models: a registry of networks and the wrapper that adds normalisation and DCRM.

Registering a network
---------------------
A registry entry is a factory called with keyword arguments only::

    factory(num_classes=int, backbone=str, width=int, axis_name=str | None, dtype=jnp.dtype)

(plus, where the network has one, a keyword of :data:`NET_OPTIONS` such as BiSeNet's ``ffm``)
and returning a Linen module called as ``net(x_normalised, train) -> (logits_native, aux_tuple)``.
A module class whose fields include those five names is such a factory, as is a function::

    @register("afpnet")
    def _afpnet(num_classes, backbone, width, axis_name, dtype):
        return AFPNet(num_classes=num_classes, depth=resnet_depth(backbone), ...)

Nets built on :class:`~sfs_jax.models.resnet.ResNet` should name it ``backbone`` (the pretrained
loader finds the ResNet sub-tree by its torchvision-like names either way).

Using one
---------
``create(name, num_classes, dcrm=...)`` (or ``create_from_config(config.model, C)``) returns a
:class:`SegmentationModel`; its ``__call__(images, train=False)`` normalises uint8 (or 0..255 float)
RGB images, runs the net, applies DCRM at its placement and returns float32 logits at the input's
H×W (plus the upsampled auxiliary logits when ``train=True``).
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from sfs_jax.models.dcrm import DCRM, PLACEMENTS, DCRMConfig, parse_dcrm
from sfs_jax.models.layers import Dtype, dtype_from_name, normalize_images, resize

MODELS: dict[str, Callable[..., nn.Module]] = {}
__all__ = ["DCRM", "MODELS", "PLACEMENTS", "DCRMConfig", "SegmentationModel", "create",
           "create_from_config", "model_names", "parse_dcrm", "register"]


def register(name: str) -> Callable[[Callable[..., nn.Module]], Callable[..., nn.Module]]:
    """Decorator adding a network factory to :data:`MODELS` under ``name`` (see the module doc)."""

    def add(factory: Callable[..., nn.Module]) -> Callable[..., nn.Module]:
        if name in MODELS and MODELS[name] is not factory:
            raise ValueError(f"model '{name}' is already registered")
        MODELS[name] = factory
        return factory

    return add


class SegmentationModel(nn.Module):
    """normalise → net → DCRM (at ``placement``) → float32 logits at the input's resolution.

    ``placement='output'`` (the paper) upsamples the native logits bilinearly to H×W and refines
    there; ``'head'`` refines at the net's native stride and upsamples afterwards (far cheaper).
    ``freeze_net=True`` (the DCRM probe) runs the net in inference mode (BatchNorm statistics
    used, never updated), stops gradients at its logits and drops its auxiliary heads: only DCRM
    learns.
    """

    net: nn.Module
    num_classes: int
    dcrm: DCRMConfig | None = None
    placement: str = "output"
    freeze_net: bool = False
    axis_name: str | None = None
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, images: jax.Array, train: bool = False
                 ) -> jax.Array | tuple[jax.Array, tuple[jax.Array, ...]]:
        if self.placement not in PLACEMENTS:
            raise ValueError(f"placement must be one of {PLACEMENTS}, got '{self.placement}'")
        size = images.shape[1:3]
        x = normalize_images(images, self.dtype)
        if self.freeze_net:
            logits, aux = self.net(x, False)
            logits, aux = jax.lax.stop_gradient(logits), ()
        else:
            logits, aux = self.net(x, train)
        refine = None
        if self.dcrm is not None:
            refine = DCRM(self.num_classes, filter=self.dcrm.filter, asn=self.dcrm.asn,
                          pool=self.dcrm.pool, upsample=self.dcrm.upsample,
                          hidden=self.dcrm.hidden, conv_kernel=self.dcrm.conv_kernel,
                          axis_name=self.axis_name, dtype=self.dtype,
                          name="dcrm")
        if refine is not None and self.placement == "head":
            logits = refine(logits, train)
        logits = resize(logits, size, "bilinear")
        if refine is not None and self.placement == "output":
            logits = refine(logits, train)
        logits = logits.astype(jnp.float32)
        if not train:
            return logits
        return logits, tuple(resize(a, size, "bilinear").astype(jnp.float32) for a in aux)


#: ``config.model`` keys that only some networks take, with the value every other network
#: accepts (and ignores): a factory that takes the keyword gets it, any other refuses a
#: non-default value. ``ffm``: BiSeNet's FFM attention (``models.bisenet.FFMS``).
NET_OPTIONS: dict[str, Any] = {"ffm": "v1"}


def _takes(factory: Callable[..., nn.Module], key: str) -> bool:
    fields = getattr(factory, "__dataclass_fields__", None)
    if fields is not None:
        return key in fields
    return key in inspect.signature(factory).parameters


def create(name: str, num_classes: int, *, dcrm: Mapping[str, Any] | DCRMConfig | None = None,
           backbone: str = "resnet18", width: int = 128, axis_name: str | None = None,
           dtype: Dtype | str = jnp.float32, freeze_net: bool = False,
           **options: Any) -> SegmentationModel:
    """Build the registered network ``name`` wrapped in a :class:`SegmentationModel`.

    ``options``: keys of :data:`NET_OPTIONS` (e.g. ``ffm='bn'`` for BiSeNet), passed to the
    factories that take them; a non-default value for a network without it is a ``ValueError``.
    ``freeze_net=True`` (the DCRM probe) runs the net in inference mode, stops gradients at its
    logits and drops its auxiliary heads.
    """
    if name not in MODELS:
        raise ValueError(f"unknown model '{name}' (known: {', '.join(sorted(MODELS))})")
    dtype = dtype_from_name(dtype)
    dcrm_config, placement = parse_dcrm(dcrm)
    factory = MODELS[name]
    net_kw = {}
    for key, value in options.items():
        if key not in NET_OPTIONS:
            raise ValueError(f"unknown model option '{key}' (known: {sorted(NET_OPTIONS)})")
        if _takes(factory, key):
            net_kw[key] = value
        elif value != NET_OPTIONS[key]:
            raise ValueError(f"model.{key}={value!r} does not apply to model '{name}'")
    net = factory(num_classes=num_classes, backbone=backbone, width=width,
                  axis_name=axis_name, dtype=dtype, **net_kw)
    return SegmentationModel(net=net, num_classes=num_classes, dcrm=dcrm_config,
                             placement=placement, axis_name=axis_name, dtype=dtype,
                             freeze_net=freeze_net)


def create_from_config(model_config: Any, num_classes: int, axis_name: str | None = None,
                       dtype: Dtype | str = jnp.float32,
                       freeze_net: bool = False) -> SegmentationModel:
    """:func:`create` from ``config.model`` (keys of ``config.base_config().model``).

    ``model.pretrained`` is not read here: weights enter after ``init`` via
    :func:`sfs_jax.models.weights.apply_pretrained`.
    """
    options = {k: model_config[k] for k in NET_OPTIONS if k in model_config}
    return create(model_config.name, num_classes, dcrm=model_config.dcrm,
                  backbone=model_config.backbone, width=int(model_config.width),
                  axis_name=axis_name, dtype=dtype, freeze_net=freeze_net, **options)


def model_names() -> Sequence[str]:
    return tuple(sorted(MODELS))


# Networks register themselves on import (after `register` exists, so they may import it from here).
from sfs_jax.models import afpnet as _afpnet  # noqa: E402,F401
from sfs_jax.models import bisenet as _bisenet  # noqa: E402,F401
from sfs_jax.models import erfpspnet as _erfpspnet  # noqa: E402,F401
from sfs_jax.models import inception_fcn as _inception_fcn  # noqa: E402,F401
from sfs_jax.models import segnet as _segnet  # noqa: E402,F401
from sfs_jax.models import swiftnet as _swiftnet  # noqa: E402,F401
