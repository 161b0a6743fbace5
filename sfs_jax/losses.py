"""Segmentation losses: cross-entropy with an ignore label, OHEM cross-entropy, auxiliary heads.

Everything is computed in float32 whatever dtype the network ran in, works under ``jit`` with static
shapes, and never leaves the device (no host round trip to count hard pixels).

OHEM follows the BiSeNet reference recipe (``OhemCELoss``): the selection is made over **all pixels
of the batch at once** (the local batch of each device under ``pmap``/``shard_map``), not per image.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp

IGNORE = 255

# Float32 bit patterns of non-negative floats are ordered like the floats themselves; +inf is the
# largest such pattern. A bisection over [0, +inf] needs at most 31 halvings to isolate one pattern.
_INF_BITS = 0x7F800000
_BISECT_ITERS = 31


def _pixel_losses(logits: jax.Array, labels: jax.Array, ignore: int) -> tuple[jax.Array, jax.Array]:
    """Per-pixel negative log-likelihood (0 where invalid) and the validity mask.

    Labels outside ``[0, C)`` other than ``ignore`` are treated as invalid too: the data pipeline
    rejects such labels with a clear error, and inside ``jit`` there is no way to raise one.
    """
    if logits.shape[:-1] != labels.shape:
        raise ValueError(
            f"logits {logits.shape} and labels {labels.shape} disagree: logits must be [..., C] "
            "with the labels' shape before the class axis"
        )
    num_classes = logits.shape[-1]
    labels = labels.astype(jnp.int32)
    valid = (labels != ignore) & (labels >= 0) & (labels < num_classes)
    logp = jax.nn.log_softmax(logits.astype(jnp.float32), axis=-1)
    safe = jnp.where(valid, labels, 0)
    nll = -jnp.take_along_axis(logp, safe[..., None], axis=-1)[..., 0]
    return jnp.where(valid, nll, 0.0), valid


def cross_entropy(logits: jax.Array, labels: jax.Array, ignore: int = IGNORE) -> jax.Array:
    """Mean cross-entropy over the valid pixels; 0 (not NaN) when no pixel is valid."""
    nll, valid = _pixel_losses(logits, labels, ignore)
    count = valid.sum()
    return nll.sum() / jnp.maximum(count, 1).astype(jnp.float32)


def kth_largest_nonnegative(x: jax.Array, k: jax.Array) -> jax.Array:
    """The exact ``k``-th largest entry of non-negative ``x`` (``1 <= k <= x.size``), sort-free.

    Bisection over float32 bit patterns (monotone in the value for non-negative floats): 31 passes
    that each count ``x >= v``. Every pass is an elementwise compare plus a reduction, so the cost
    is O(31·N) memory traffic with static shapes, versus O(N log N) for a sort and a dynamic ``k``
    that ``lax.top_k`` cannot take.
    """
    bits = jax.lax.bitcast_convert_type(x.astype(jnp.float32).ravel(), jnp.int32)
    k = jnp.asarray(k, jnp.int32)

    def body(_, bounds):
        lo, hi = bounds  # invariant: count(bits >= lo) >= k > count(bits >= hi)
        mid = lo + (hi - lo) // 2
        enough = (bits >= mid).sum() >= k
        return jnp.where(enough, mid, lo), jnp.where(enough, hi, mid)

    lo, _ = jax.lax.fori_loop(
        0, _BISECT_ITERS, body, (jnp.int32(0), jnp.int32(_INF_BITS + 1)), unroll=False
    )
    return jax.lax.bitcast_convert_type(lo, jnp.float32)


def _top_k_weights(x: jax.Array, k: jax.Array) -> jax.Array:
    """0/1 weights (fractional on ties) that select the ``k`` largest entries of non-negative ``x``.

    ``sum(weights * x) == sum of the k largest`` exactly; ties at the k-th value share the
    remaining weight evenly, so the gradient does not depend on an arbitrary tie order.
    """
    kth = kth_largest_nonnegative(x, k)
    above = x > kth
    at = x == kth
    n_above = above.sum()
    share = (k - n_above).astype(jnp.float32) / jnp.maximum(at.sum(), 1).astype(jnp.float32)
    return above.astype(jnp.float32) + at.astype(jnp.float32) * share


def _ohem(logits: jax.Array, labels: jax.Array, thresh: float, min_kept_div: int,
          ignore: int) -> tuple[jax.Array, jax.Array]:
    """OHEM loss and the fraction of valid pixels it kept (a training diagnostic)."""
    if not 0.0 < thresh <= 1.0:
        raise ValueError(f"train.ohem_thresh must be in (0, 1], got {thresh}")
    if min_kept_div < 1:
        raise ValueError(f"train.ohem_min_kept_div must be >= 1, got {min_kept_div}")
    nll, valid = _pixel_losses(logits, labels, ignore)
    n_valid = valid.sum()
    n_min = n_valid // min_kept_div
    hard = valid & (nll > -math.log(thresh))  # p(true class) < thresh
    n_hard = hard.sum()

    def hard_weights(_):
        return hard.astype(jnp.float32)

    def top_weights(_):
        # Ignored pixels carry loss 0, which can only fill ties at 0 and adds nothing to the sum.
        return _top_k_weights(nll, jnp.maximum(n_min, 1))

    # The selection is a choice of pixels, not something to differentiate: stop the gradient.
    weights = jax.lax.stop_gradient(
        jax.lax.cond(n_hard >= n_min, hard_weights, top_weights, None)
    )
    kept = weights.sum()
    loss = (weights * nll).sum() / jnp.maximum(kept, 1.0)
    return loss, kept / jnp.maximum(n_valid, 1).astype(jnp.float32)


def ohem_cross_entropy(logits: jax.Array, labels: jax.Array, thresh: float = 0.7,
                       min_kept_div: int = 16, ignore: int = IGNORE) -> jax.Array:
    """Online hard example mining cross-entropy (BiSeNet's ``OhemCELoss``), over the whole batch.

    Keeps the valid pixels whose probability of the true class is below ``thresh`` (loss >
    −ln thresh). When fewer than ``n_min = valid // min_kept_div`` qualify, keeps the ``n_min``
    largest losses instead. Returns the mean over the kept pixels (0 when none is kept). The
    n_min-th largest loss is found by a sort-free bisection, only inside the ``lax.cond`` branch
    that needs it.
    """
    return _ohem(logits, labels, thresh, min_kept_div, ignore)[0]


def _loss_fn(train_config: Mapping[str, Any]):
    kind = train_config["loss"]
    if kind == "ce":
        return lambda lg, lb: (cross_entropy(lg, lb), None)
    if kind == "ohem":
        thresh = float(train_config["ohem_thresh"])
        div = int(train_config["ohem_min_kept_div"])
        return lambda lg, lb: _ohem(lg, lb, thresh, div, IGNORE)
    raise ValueError(f"train.loss must be 'ohem' or 'ce', got {kind!r}")


def pixel_accuracy(logits: jax.Array, labels: jax.Array, ignore: int = IGNORE) -> jax.Array:
    """Fraction of valid pixels whose argmax is the label (0 when none is valid)."""
    labels = labels.astype(jnp.int32)
    valid = (labels != ignore) & (labels >= 0) & (labels < logits.shape[-1])
    correct = (jnp.argmax(logits, axis=-1) == labels) & valid
    return correct.sum() / jnp.maximum(valid.sum(), 1).astype(jnp.float32)


def segmentation_loss(logits: jax.Array, aux: Sequence[jax.Array], labels: jax.Array,
                      train_config: Mapping[str, Any]) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Main loss on the final (DCRM) logits + ``train.aux_weight`` × each auxiliary head's loss.

    All heads use the same loss (``train.loss``: 'ohem' | 'ce') and must already be at label
    resolution (the model wrapper upsamples them). Metrics: 'loss' (the total), 'main_loss',
    'aux_loss' (unweighted sum over the auxiliary heads; 0 without any), 'pixel_accuracy' of the
    main logits, and 'ohem_kept' (fraction of valid pixels OHEM kept in the main loss) with OHEM.
    """
    fn = _loss_fn(train_config)
    with jax.named_scope("loss"):  # profiles group by scope
        main, kept = fn(logits, labels)
        aux_losses = [fn(a, labels)[0] for a in aux]
    aux_total = sum(aux_losses, jnp.float32(0.0))
    loss = main + float(train_config["aux_weight"]) * aux_total
    metrics = {
        "loss": loss,
        "main_loss": main,
        "aux_loss": aux_total,
        "pixel_accuracy": pixel_accuracy(logits, labels),
    }
    if kept is not None:
        metrics["ohem_kept"] = kept
    return loss, metrics
