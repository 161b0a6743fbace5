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

import dataclasses
import inspect
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from sfs_jax.models.dcrm import DCRM, FILTERS, UPSAMPLES
from sfs_jax.models.layers import Dtype, normalize_images, resize

MODELS: dict[str, Callable[..., nn.Module]] = {}
PLACEMENTS = ("output", "head")


def register(name: str) -> Callable[[Callable[..., nn.Module]], Callable[..., nn.Module]]:
    """Decorator adding a network factory to :data:`MODELS` under ``name`` (see the module doc)."""

    def add(factory: Callable[..., nn.Module]) -> Callable[..., nn.Module]:
        if name in MODELS and MODELS[name] is not factory:
            raise ValueError(f"model '{name}' is already registered")
        MODELS[name] = factory
        return factory

    return add


@dataclasses.dataclass(frozen=True)
class DCRMConfig:
    """DCRM hyper-parameters (see :class:`~sfs_jax.models.dcrm.DCRM`); validated on construction."""

    filter: str = "dynamic"
    asn: bool = True
    pool: int = 20
    upsample: str = "bilinear"
    hidden: tuple[int, ...] = (32,)

    def __post_init__(self) -> None:
        if self.filter not in FILTERS:
            raise ValueError(f"model.dcrm.filter must be one of {FILTERS}, got '{self.filter}'")
        if self.upsample not in UPSAMPLES:
            raise ValueError(
                f"model.dcrm.upsample must be one of {UPSAMPLES}, got '{self.upsample}'")
        if isinstance(self.pool, bool) or not isinstance(self.pool, int) or self.pool < 1:
            raise ValueError(f"model.dcrm.pool must be a positive int, got {self.pool!r}")
        hidden = tuple(self.hidden)
        if not all(isinstance(h, int) and h > 0 for h in hidden):
            raise ValueError(f"model.dcrm.hidden must be positive ints, got {self.hidden!r}")
        object.__setattr__(self, "hidden", hidden)


_DCRM_KEYS = {f.name for f in dataclasses.fields(DCRMConfig)} | {"enabled", "placement"}


def parse_dcrm(dcrm: Mapping[str, Any] | DCRMConfig | None) -> tuple[DCRMConfig | None, str]:
    """``None`` / a mapping of ``config.model.dcrm``'s keys / a DCRMConfig → (config, placement).

    ``enabled=False`` gives ``(None, placement)``; an unknown key is a ``ValueError`` naming it.
    """
    if dcrm is None:
        return None, "output"
    if isinstance(dcrm, DCRMConfig):
        return dcrm, "output"
    values = dict(dcrm.items())
    unknown = sorted(set(values) - _DCRM_KEYS)
    if unknown:
        raise ValueError(f"unknown model.dcrm key(s) {unknown} (known: {sorted(_DCRM_KEYS)})")
    placement = values.pop("placement", "output")
    if placement not in PLACEMENTS:
        raise ValueError(f"model.dcrm.placement must be one of {PLACEMENTS}, got '{placement}'")
    if not values.pop("enabled", True):
        return None, placement
    if "hidden" in values:
        values["hidden"] = tuple(values["hidden"])
    return DCRMConfig(**values), placement


def _as_dtype(dtype: Dtype | str) -> Any:
    if isinstance(dtype, str):
        names = {"float32": jnp.float32, "bfloat16": jnp.bfloat16, "float16": jnp.float16}
        if dtype not in names:
            raise ValueError(f"unknown dtype '{dtype}' (known: {sorted(names)})")
        return names[dtype]
    return dtype


class SegmentationModel(nn.Module):
    """normalise → net → DCRM (at ``placement``) → float32 logits at the input's resolution.

    ``placement='output'`` (the paper) upsamples the native logits bilinearly to H×W and refines
    there; ``'head'`` refines at the net's native stride and upsamples afterwards (far cheaper).
    """

    net: nn.Module
    num_classes: int
    dcrm: DCRMConfig | None = None
    placement: str = "output"
    axis_name: str | None = None
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, images: jax.Array, train: bool = False
                 ) -> jax.Array | tuple[jax.Array, tuple[jax.Array, ...]]:
        if self.placement not in PLACEMENTS:
            raise ValueError(f"placement must be one of {PLACEMENTS}, got '{self.placement}'")
        size = images.shape[1:3]
        x = normalize_images(images, self.dtype)
        logits, aux = self.net(x, train)
        refine = None
        if self.dcrm is not None:
            refine = DCRM(self.num_classes, filter=self.dcrm.filter, asn=self.dcrm.asn,
                          pool=self.dcrm.pool, upsample=self.dcrm.upsample,
                          hidden=self.dcrm.hidden, axis_name=self.axis_name, dtype=self.dtype,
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
           dtype: Dtype | str = jnp.float32, **options: Any) -> SegmentationModel:
    """Build the registered network ``name`` wrapped in a :class:`SegmentationModel`.

    ``options``: keys of :data:`NET_OPTIONS` (e.g. ``ffm='bn'`` for BiSeNet), passed to the
    factories that take them; a non-default value for a network without it is a ``ValueError``.
    """
    if name not in MODELS:
        raise ValueError(f"unknown model '{name}' (known: {', '.join(sorted(MODELS))})")
    dtype = _as_dtype(dtype)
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
                             placement=placement, axis_name=axis_name, dtype=dtype)


def create_from_config(model_config: Any, num_classes: int, axis_name: str | None = None,
                       dtype: Dtype | str = jnp.float32) -> SegmentationModel:
    """:func:`create` from ``config.model`` (keys of ``config.base_config().model``).

    ``model.pretrained`` is not read here: weights enter after ``init`` via
    :func:`sfs_jax.models.weights.apply_pretrained`.
    """
    dcrm = model_config.get("dcrm", None)
    options = {k: model_config.get(k) for k in NET_OPTIONS if model_config.get(k) is not None}
    return create(model_config.name, num_classes, dcrm=dcrm,
                  backbone=model_config.get("backbone", "resnet18"),
                  width=int(model_config.get("width", 128)), axis_name=axis_name, dtype=dtype,
                  **options)


def model_names() -> Sequence[str]:
    return tuple(sorted(MODELS))


# Networks register themselves on import (after `register` exists, so they may import it from here).
from sfs_jax.models import afpnet as _afpnet  # noqa: E402,F401
from sfs_jax.models import bisenet as _bisenet  # noqa: E402,F401
from sfs_jax.models import erfpspnet as _erfpspnet  # noqa: E402,F401
from sfs_jax.models import inception_fcn as _inception_fcn  # noqa: E402,F401
from sfs_jax.models import segnet as _segnet  # noqa: E402,F401
from sfs_jax.models import swiftnet as _swiftnet  # noqa: E402,F401
