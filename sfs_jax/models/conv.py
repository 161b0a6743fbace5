"""2-D convolution formulations, chosen by shape and CPU, with a matmul backward pass.

XLA's CPU convolution is close to PyTorch's in the forward pass, but on an AVX2 CPU its backward
convolutions (the input and the weight gradient) are not: they were most of a BiSeNet training
step's gap to PyTorch on a 2-core CPU, while XLA's float32 matmul runs as fast as PyTorch's. So
ungrouped convolutions here can have a hand-written VJP made of matmuls:

- weight gradient ``dW[tap] = x_tapᵀ · dy``, one matmul per kernel tap (``x_tap``: a strided
  slice of the padded input, read in place; no im2col matrix is built or transposed); where
  ``dy`` is large (at the study's batch of 8: DCRM's filter generator at full resolution, the
  stem at half) the products run band by band of output rows, so that each band's slices stay
  in cache across the taps (:func:`choose_weight_grad`);
- input gradient ``dx = col2im(dy · Wᵀ)``: the same slices scattered back (each one padded into
  place, strides as interior padding, then summed), or for large maps XLA's own transposed
  convolution where that is faster (:func:`choose_input_grad`).

The forward pass stays XLA's convolution except where an output side is 1 or 2 pixels, where XLA
is pathological and one im2col matmul is 20–60× faster. 1×1 convolutions are plain matmuls.

Which backward wins depends on the CPU (:func:`choose_grads`): on an AVX2 CPU (AMD EPYC Zen 1)
the matmul backward, with the max-pool backward's rewrite, took BiSeNet's training step at
8×128×192 from 1.71× PyTorch's time to 1.04×, while on an AVX-512 CPU (AMD EPYC Zen 5) XLA's
own backward was the faster one for k > 1 kernels on large maps, so there those convolutions
are left to XLA whole (1×1 convolutions and im2col forwards keep the matmul VJP).
``SFS_JAX_CONV`` (one of :data:`CONV_METHODS`) sets the default formulation of a process, e.g.
where ``python -m sfs_jax.benchmarks.torch_compare --baseline`` finds another faster, or on a
cluster of mixed CPUs, where each host would otherwise trace its own choice.
"""

from __future__ import annotations

import contextlib
import functools
import importlib
import os
from collections.abc import Iterator, Mapping, Sequence

import jax
import jax.numpy as jnp
from jax import lax

Pads = tuple[tuple[int, int], tuple[int, int]]

CONV_METHODS = ("auto", "matmul_grads", "xla", "im2col", "matmul_vjp")
CONV_ENV = "SFS_JAX_CONV"


def method_from_env(env: Mapping[str, str] = os.environ) -> str:
    """The process's default formulation: ``SFS_JAX_CONV`` if set, else ``'auto'``. Read when
    the module is imported, so an unknown value stops the import with this error."""
    method = env.get(CONV_ENV, "").strip() or "auto"
    if method not in CONV_METHODS:
        raise ValueError(f"{CONV_ENV}={method!r}: a conv method must be one of {CONV_METHODS}")
    return method


_conv_method = [method_from_env()]
_recorders: list[list[tuple]] = []


@contextlib.contextmanager
def conv_method(method: str) -> Iterator[None]:
    """Force the formulation of every convolution traced inside the block (benchmarks, tests).

    ``'matmul_grads'`` is XLA's forward where it is fast (im2col where an output side is ≤ 2,
    a matmul for 1×1) with the matmul backward everywhere; ``'auto'`` (the default) is the same
    except where :func:`choose_grads` leaves a convolution to XLA whole; ``'xla'`` is
    ``lax.conv_general_dilated`` forward and backward (what ``flax.linen.Conv`` does);
    ``'im2col'`` is the im2col forward with the gradients autodiff derives from it;
    ``'matmul_vjp'`` is the matmul backward under the im2col forward everywhere (where
    ``'matmul_grads'`` keeps XLA's forward). The default is ``'auto'`` or
    ``SFS_JAX_CONV``'s value (:func:`method_from_env`). The choice is made at trace time: a
    compiled function keeps its formulation.
    """
    if method not in CONV_METHODS:
        raise ValueError(f"conv method must be one of {CONV_METHODS}, got '{method}'")
    previous = _conv_method[0]
    _conv_method[0] = method
    try:
        yield
    finally:
        _conv_method[0] = previous


@contextlib.contextmanager
def record_convs() -> Iterator[list[tuple]]:
    """Collect ``(x_shape, kernel_shape, strides, padding, dilation, groups)`` of every
    convolution traced inside the block (the per-shape benchmark reads a network's convs so)."""
    found: list[tuple] = []
    _recorders.append(found)
    try:
        yield found
    finally:
        _recorders.remove(found)


def conv_out(n: int, k: int, s: int, d: int, pad: tuple[int, int]) -> int:
    """Output length of a convolution along one axis."""
    return (n + pad[0] + pad[1] - d * (k - 1) - 1) // s + 1


def choose_conv(x_shape: Sequence[int], kernel_shape: Sequence[int], strides: Sequence[int],
                padding: Sequence[tuple[int, int]], groups: int = 1,
                dilation: Sequence[int] = (1, 1)) -> str:
    """The forward formulation: ``'dot'`` (1×1), ``'im2col'`` or ``'xla'``.

    XLA's CPU convolution is pathological on maps smaller than the kernel: a 3×3 512→512 conv on
    a 4×2×3×512 map took 190–450 ms forward against 3–11 ms as one im2col matmul on a 2-core
    Xeon; from 3×3 outputs up the two are within noise, and on large maps XLA's own forward is
    faster (the im2col copy costs memory traffic). Grouped convolutions always use XLA's.
    """
    kh, kw = int(kernel_shape[0]), int(kernel_shape[1])
    method = _conv_method[0]
    if groups != 1 or len(x_shape) != 4 or method == "xla":
        return "xla"
    if kh == kw == 1 and all(tuple(p) == (0, 0) for p in padding):
        return "dot"
    if method in ("im2col", "matmul_vjp"):
        return "im2col"
    ho = conv_out(int(x_shape[1]), kh, int(strides[0]), int(dilation[0]), tuple(padding[0]))
    wo = conv_out(int(x_shape[2]), kw, int(strides[1]), int(dilation[1]), tuple(padding[1]))
    return "im2col" if min(ho, wo) <= 2 else "xla"


@functools.cache
def cpu_features() -> frozenset[str]:
    """The host CPU's instruction-set extensions as NumPy detected them (``'AVX512F'``, …);
    empty where NumPy does not say."""
    for name in ("numpy._core._multiarray_umath", "numpy.core._multiarray_umath"):
        try:
            found = importlib.import_module(name).__cpu_features__
        except (ImportError, AttributeError):
            continue
        return frozenset(k for k, on in found.items() if on)
    return frozenset()


#: On CPUs with AVX-512, convolutions with XLA's forward (k > 1, output sides > 2) on input maps
#: of at least this many pixels (32×48), with at least this many output channels, keep XLA's own
#: backward under ``'auto'``.
XLA_GRADS_MIN_PIXELS = 1536
XLA_GRADS_MIN_CHANNELS = 64


def choose_grads(x_shape: Sequence[int], kernel_shape: Sequence[int],
                 backend: str | None = None, features: frozenset[str] | None = None) -> str:
    """The backward of a convolution under ``'auto'``: ``'xla'`` (XLA's convolution, forward
    and autodiff backward) or ``'matmul'`` (the matmul VJP).

    Measured on two CPU kinds (docs/BENCHMARKS.md, "BiSeNet against PyTorch, and the
    convolution backward by CPU kind"). With AVX2 only (AMD EPYC Zen 1) the matmul backward was
    1.5–2.3× faster than XLA's weight gradient on every BiSeNet shape, and BiSeNet's training
    step with it 0.83× of the step with XLA's. With AVX-512 (AMD EPYC Zen 5) XLA's backward on
    maps from 32×48 up and the matmul one below took the step to 0.84–0.94× of the matmul
    backward everywhere, at batch 8 at 128×192, 2 at 320² and 4 at 64×96 alike (XLA's on every
    map stays pathological on maps of 2×3). Narrow outputs keep the matmul backward: DCRM's
    3×3 11→32 generator at 8×128×192, whose dW runs in bands, took 38 ms that way against XLA's
    67 (dx + dW alone). The caller applies it only where the forward is XLA's (k > 1, output
    sides > 2). Off the CPU (``jax.default_backend()`` when ``backend`` is None) nothing was
    measured and the choice stays the matmul backward. ``features`` defaults to
    :func:`cpu_features`."""
    if (backend or jax.default_backend()) != "cpu":
        return "matmul"
    features = cpu_features() if features is None else features
    pixels = int(x_shape[1]) * int(x_shape[2])
    wide = int(kernel_shape[-1]) >= XLA_GRADS_MIN_CHANNELS
    big = pixels >= XLA_GRADS_MIN_PIXELS
    return "xla" if "AVX512F" in features and big and wide else "matmul"


def choose_input_grad(x_shape: Sequence[int], kernel_shape: Sequence[int],
                      strides: Sequence[int]) -> str:
    """How the matmul VJP computes dx: ``'xla'`` (XLA's transposed convolution) or ``'col2im'``.

    Measured per shape at BiSeNet's training sizes (``python -m sfs_jax.benchmarks.conv_grads``,
    docs/BENCHMARKS.md): XLA's transposed convolution was the faster dx at stride 1 on maps from
    8 pixels a side up, col2im on smaller maps and at stride 2. (dW, per tap or in bands as
    :func:`choose_weight_grad` says, was 1.5–2.3× faster than XLA's weight gradient on every
    BiSeNet shape, the 3-channel stem included.)
    """
    kh, kw, _, _ = (int(s) for s in kernel_shape)
    ho, wo = int(x_shape[1]) // int(strides[0]), int(x_shape[2]) // int(strides[1])
    stride1 = tuple(int(s) for s in strides) == (1, 1)
    return "xla" if stride1 and kh * kw > 1 and min(ho, wo) >= 8 else "col2im"


#: dW runs in bands of output rows (:func:`weight_grad_bands`) where ``dy`` holds at least
#: BAND_MIN_BYTES, each band's ``dy`` about BAND_BYTES.
BAND_MIN_BYTES = 8 << 20
BAND_BYTES = 1 << 20


def choose_weight_grad(dy_shape: Sequence[int], itemsize: int, backend: str | None = None
                       ) -> int:
    """Output rows per band of the weight gradient, or 0 for one product per tap over the map.

    Per tap, each of the kh·kw products reads the whole ``dy`` and a slice of the input again;
    once they outgrow the cache the products are bound by memory (the 3×3 11→32 conv of DCRM's
    generator on 8×128×192: 16 GFLOP/s). Band by band (about 1 MB of ``dy`` each) dW alone ran
    3× faster there and 1.25–1.9× at the 7×7 stem, at one thread and two, and dx + dW 1.5× and
    1.2× at two (``python -m sfs_jax.benchmarks.conv_grads --dcrm``); on maps of a few MB (3×3
    64→64 at 32×48 and smaller) the two were level (docs/BENCHMARKS.md, "DCRM's overhead"). The
    rule is about a CPU's cache: on other backends (``jax.default_backend()`` when ``backend``
    is None) dW stays per tap, where a loop of small products would cost kernel launches."""
    if (backend or jax.default_backend()) != "cpu":
        return 0
    b, ho, wo, co = (int(n) for n in dy_shape)
    row_bytes = b * wo * co * itemsize
    if row_bytes * ho < BAND_MIN_BYTES:
        return 0
    return max(1, BAND_BYTES // row_bytes)


def _pad_input(x: jax.Array, padding: Pads) -> jax.Array:
    if any(padding[0]) or any(padding[1]):
        return jnp.pad(x, ((0, 0), padding[0], padding[1], (0, 0)))
    return x


def _tap(xp: jax.Array, i: int, j: int, out_h: int, out_w: int, strides: tuple[int, int],
         dilation: tuple[int, int]) -> jax.Array:
    """``[B, out_h, out_w, Ci]``: what kernel tap ``(i, j)`` reads of the padded input."""
    (sh, sw), (dh, dw) = strides, dilation
    b, _, _, ci = xp.shape
    return lax.slice(xp, (0, i * dh, j * dw, 0),
                     (b, i * dh + (out_h - 1) * sh + 1, j * dw + (out_w - 1) * sw + 1, ci),
                     (1, sh, sw, 1))


def im2col(x: jax.Array, ksize: tuple[int, int], strides: tuple[int, int],
           dilation: tuple[int, int], padding: Pads) -> jax.Array:
    """``[B, Ho, Wo, kh·kw·Ci]``: the strided slices of the padded input, tap-major."""
    kh, kw = ksize
    _, h, w, _ = x.shape
    ho = conv_out(h, kh, strides[0], dilation[0], padding[0])
    wo = conv_out(w, kw, strides[1], dilation[1], padding[1])
    x = _pad_input(x, padding)
    taps = [_tap(x, i, j, ho, wo, strides, dilation) for i in range(kh) for j in range(kw)]
    return taps[0] if len(taps) == 1 else jnp.concatenate(taps, axis=-1)


def col2im(dcols: jax.Array, x_shape: Sequence[int], ksize: tuple[int, int],
           strides: tuple[int, int], dilation: tuple[int, int], padding: Pads) -> jax.Array:
    """The transpose of :func:`im2col`: each tap's slice padded back into place, summed."""
    kh, kw = ksize
    (sh, sw), (dh, dw) = strides, dilation
    b, h, w, ci = (int(s) for s in x_shape)
    hp, wp = h + sum(padding[0]), w + sum(padding[1])
    _, ho, wo, _ = dcols.shape
    zero = jnp.zeros((), dcols.dtype)
    total = None
    for t, (i, j) in enumerate((i, j) for i in range(kh) for j in range(kw)):
        piece = dcols[..., t * ci:(t + 1) * ci]
        top, left = i * dh, j * dw
        placed = lax.pad(piece, zero, ((0, 0, 0),
                                       (top, hp - top - (ho - 1) * sh - 1, sh - 1),
                                       (left, wp - left - (wo - 1) * sw - 1, sw - 1),
                                       (0, 0, 0)))
        total = placed if total is None else total + placed
    return total[:, padding[0][0]:padding[0][0] + h, padding[1][0]:padding[1][0] + w, :]


def _xla_conv(x: jax.Array, kernel: jax.Array, strides: tuple[int, int], padding: Pads,
              dilation: tuple[int, int], groups: int = 1) -> jax.Array:
    return lax.conv_general_dilated(x, kernel, strides, padding, rhs_dilation=dilation,
                                    dimension_numbers=("NHWC", "HWIO", "NHWC"),
                                    feature_group_count=groups)


def weight_grad_taps(x: jax.Array, dy: jax.Array, ksize: tuple[int, int],
                     strides: tuple[int, int], dilation: tuple[int, int], padding: Pads
                     ) -> jax.Array:
    """``dW`` (HWIO) as one ``dyᵀ · x_tap`` matmul per tap: ``dyᵀ`` is transposed once and each
    strided slice of the input is read in place, so no im2col matrix is built or transposed."""
    kh, kw = ksize
    b, _, _, ci = x.shape
    _, ho, wo, co = dy.shape
    dyt = dy.reshape(b * ho * wo, co).T
    xp = _pad_input(x, padding)
    grads = []
    for i in range(kh):
        for j in range(kw):
            tap = _tap(xp, i, j, ho, wo, strides, dilation)
            # Transposed per tap, so that XLA emits the product with Co as its minor
            # dimension (3× faster for the 3-channel stem than a [Co, Ci] product).
            grads.append((dyt @ tap.reshape(b * ho * wo, ci)).T)
    return jnp.stack(grads).reshape(kh, kw, ci, co)


def weight_grad_bands(x: jax.Array, dy: jax.Array, ksize: tuple[int, int],
                      strides: tuple[int, int], dilation: tuple[int, int], padding: Pads,
                      rows: int) -> jax.Array:
    """``dW`` (HWIO) as :func:`weight_grad_taps`, summed over bands of ``rows`` output rows
    (the whole batch in each): a loop whose body forms every tap's product for one band, so
    the band's input rows and ``dy`` are read from cache by all the taps. Sums in float32 at
    least (bfloat16 and float16 inputs give a float32 result)."""
    kh, kw = ksize
    sh, dh = strides[0], dilation[0]
    b, _, _, ci = x.shape
    _, ho, wo, co = dy.shape
    acc = jnp.promote_types(dy.dtype, jnp.float32)
    xp = _pad_input(x, padding)

    def band(first: int | jax.Array, count: int) -> jax.Array:
        xs = lax.dynamic_slice_in_dim(xp, first * sh, (count - 1) * sh + (kh - 1) * dh + 1, 1)
        ds = lax.dynamic_slice_in_dim(dy, first, count, 1).reshape(b * count * wo, co)
        grads = []
        for i in range(kh):
            for j in range(kw):
                tap = _tap(xs, i, j, count, wo, strides, dilation)
                # [Ci, Co] with Co minor, as per tap (the 3-channel stem's fast orientation).
                grads.append(lax.dot_general(tap.reshape(b * count * wo, ci), ds,
                                             (((0,), (0,)), ((), ())),
                                             preferred_element_type=acc))
        return jnp.stack(grads)

    rows = max(1, min(int(rows), ho))
    full = ho // rows
    # The first band starts the sum, so that under shard_map the loop's carry varies over
    # devices as its bands do (a zero start would not, and check_vma refuses the loop).
    total = lax.fori_loop(1, full, lambda r, t: t + band(r * rows, rows), band(0, rows))
    if ho > full * rows:
        total = total + band(full * rows, ho - full * rows)
    return total.reshape(kh, kw, ci, co)


def weight_grad(x: jax.Array, dy: jax.Array, ksize: tuple[int, int], strides: tuple[int, int],
                dilation: tuple[int, int], padding: Pads) -> jax.Array:
    """``dW`` (HWIO) per tap or in bands of output rows, as :func:`choose_weight_grad` says (the
    banded sum is float32 for half-precision inputs; the VJP casts to the kernel's dtype)."""
    rows = choose_weight_grad(dy.shape, jnp.dtype(dy.dtype).itemsize)
    if rows:
        return weight_grad_bands(x, dy, ksize, strides, dilation, padding, rows)
    return weight_grad_taps(x, dy, ksize, strides, dilation, padding)


def _matmul(cols: jax.Array, kernel2d: jax.Array) -> jax.Array:
    return lax.dot_general(cols, kernel2d, (((3,), (0,)), ((), ())))


def _forward(x: jax.Array, kernel: jax.Array, strides: tuple[int, int], padding: Pads,
             dilation: tuple[int, int], method: str) -> jax.Array:
    kh, kw, ci, co = kernel.shape
    if method == "xla":
        return _xla_conv(x, kernel, strides, padding, dilation)
    cols = im2col(x, (kh, kw), strides, dilation, padding)
    return _matmul(cols, kernel.reshape(kh * kw * ci, co))


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4, 5))
def _conv_matmul_vjp(x: jax.Array, kernel: jax.Array, strides: tuple[int, int],
                     padding: Pads, dilation: tuple[int, int], method: str) -> jax.Array:
    return _forward(x, kernel, strides, padding, dilation, method)


def _vjp_fwd(x, kernel, strides, padding, dilation, method):
    return _forward(x, kernel, strides, padding, dilation, method), (x, kernel)


def _vjp_bwd(strides, padding, dilation, method, residuals, dy):
    x, kernel = residuals
    kh, kw, ci, co = kernel.shape
    with jax.named_scope("conv_dW"):  # scopes name the two halves in profiles
        dw = weight_grad(x, dy, (kh, kw), strides, dilation, padding).astype(kernel.dtype)
    with jax.named_scope("conv_dx"):
        if choose_input_grad(x.shape, kernel.shape, strides) == "xla":
            _, pullback = jax.vjp(lambda x: _xla_conv(x, kernel, strides, padding, dilation), x)
            (dx,) = pullback(dy)
        else:
            dcols = lax.dot_general(dy, kernel.reshape(kh * kw * ci, co),
                                    (((3,), (1,)), ((), ())))
            dx = col2im(dcols, x.shape, (kh, kw), strides, dilation, padding)
    return dx.astype(x.dtype), dw


_conv_matmul_vjp.defvjp(_vjp_fwd, _vjp_bwd)


def conv2d(x: jax.Array, kernel: jax.Array, strides: Sequence[int] = (1, 1),
           padding: Sequence[tuple[int, int]] = ((0, 0), (0, 0)),
           dilation: Sequence[int] = (1, 1), groups: int = 1) -> jax.Array:
    """NHWC × HWIO convolution, equal to ``lax.conv_general_dilated`` with explicit ``padding``
    in values and gradients (within float32 rounding: the same sums in another order)."""
    strides = (int(strides[0]), int(strides[1]))
    dilation = (int(dilation[0]), int(dilation[1]))
    padding = tuple((int(lo), int(hi)) for lo, hi in padding)
    for found in _recorders:
        found.append((tuple(x.shape), tuple(kernel.shape), strides, padding, dilation, groups))
    with jax.named_scope(conv_scope(x.shape, kernel.shape, strides)):
        return _conv2d(x, kernel, strides, padding, dilation, groups)


def conv_scope(x_shape: Sequence[int], kernel_shape: Sequence[int], strides: Sequence[int]
               ) -> str:
    """The name scope of one convolution (``conv3x3s1_64-128_at32x48``): profiles group by it."""
    kh, kw, ci, co = kernel_shape
    at = "x".join(str(n) for n in x_shape[1:-1])
    return f"conv{kh}x{kw}s{strides[0]}_{ci}-{co}_at{at}"


def _conv2d(x: jax.Array, kernel: jax.Array, strides: tuple[int, int], padding: Pads,
            dilation: tuple[int, int], groups: int) -> jax.Array:
    method = _conv_method[0]
    forward = choose_conv(x.shape, kernel.shape, strides, padding, groups, dilation)
    if (method == "xla" or groups != 1 or x.ndim != 4
            or (method == "auto" and forward == "xla"
                and choose_grads(x.shape, kernel.shape) == "xla")):
        return _xla_conv(x, kernel, strides, padding, dilation, groups)
    if method == "im2col":
        return _forward(x, kernel, strides, padding, dilation, "im2col")
    return _conv_matmul_vjp(x, kernel, strides, padding, dilation,
                            "xla" if forward == "xla" else "im2col")
