"""The shape-chosen convolution (layers.conv2d / layers.Conv) equals XLA's convolution."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfs_jax.models import layers

# (input shape, kernel shape, strides, dilation, padding): every kind of conv our nets use, on
# maps where 'auto' picks im2col (an output side <= 2) and where it keeps XLA's convolution.
CASES = [
    ((2, 2, 3, 16), (3, 3, 16, 8), (1, 1), (1, 1), ((1, 1), (1, 1))),  # last stage at 64x96
    ((2, 4, 6, 8), (3, 3, 8, 16), (2, 2), (1, 1), ((1, 1), (1, 1))),  # stride 2 to 2x3
    ((1, 5, 3, 8), (3, 3, 8, 8), (1, 1), (2, 2), ((2, 2), (2, 2))),  # dilated (ERF-PSPNet)
    ((2, 5, 7, 4), (3, 3, 4, 6), (2, 2), (1, 1), ((1, 1), (1, 1))),  # odd sizes, stride 2
    ((2, 9, 11, 3), (7, 7, 3, 8), (2, 2), (1, 1), ((3, 3), (3, 3))),  # stem
    ((1, 3, 4, 6), (1, 3, 6, 5), (1, 1), (1, 1), ((0, 0), (1, 1))),  # asymmetric 1x3
    ((2, 4, 6, 8), (1, 1, 8, 16), (2, 2), (1, 1), ((0, 0), (0, 0))),  # 1x1 stride 2 shortcut
    ((2, 1, 1, 8), (1, 1, 8, 4), (1, 1), (1, 1), ((0, 0), (0, 0))),  # 1x1 on a global average
    # Larger maps, >= 16 channels: per-tap dW with XLA's dx (stride 1) or col2im (stride 2).
    ((1, 8, 10, 16), (3, 3, 16, 8), (1, 1), (1, 1), ((1, 1), (1, 1))),
    ((1, 9, 9, 16), (3, 3, 16, 4), (1, 1), (2, 2), ((2, 2), (2, 2))),
    ((1, 9, 11, 16), (3, 3, 16, 8), (2, 2), (1, 1), ((1, 1), (1, 1))),
    ((2, 8, 9, 16), (3, 1, 16, 8), (1, 1), (1, 1), ((1, 1), (0, 0))),
]


def _xla(x, k, strides, dilation, padding):
    return jax.lax.conv_general_dilated(x, k, strides, padding, rhs_dilation=dilation,
                                        dimension_numbers=("NHWC", "HWIO", "NHWC"))


def _inputs(case, seed):
    rng = np.random.default_rng(seed)
    return (jnp.asarray(rng.standard_normal(case[0]), jnp.float32),
            jnp.asarray(rng.standard_normal(case[1]), jnp.float32), rng)


@pytest.mark.parametrize("method", ["auto", "matmul_grads", "im2col", "matmul_vjp"])
@pytest.mark.parametrize("case", CASES, ids=[str(c[0]) + str(c[1][:2]) for c in CASES])
def test_conv2d_values_and_gradients_equal_xla(case, method):
    _, _, strides, dilation, padding = case
    x, k, rng = _inputs(case, 0)

    def ours(x, k):
        with layers.conv_method(method):
            return layers.conv2d(x, k, strides, padding, dilation)

    ref = _xla(x, k, strides, dilation, padding)
    out = ours(x, k)
    assert out.shape == ref.shape
    np.testing.assert_allclose(out, ref, rtol=1e-5, atol=1e-4)
    ct = jnp.asarray(rng.standard_normal(ref.shape), jnp.float32)
    g_ref = jax.grad(lambda x, k: jnp.vdot(_xla(x, k, strides, dilation, padding), ct),
                     argnums=(0, 1))(x, k)
    g_out = jax.grad(lambda x, k: jnp.vdot(ours(x, k), ct), argnums=(0, 1))(x, k)
    for a, b in zip(g_out, g_ref, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("input_grad", ["xla", "col2im"])
def test_every_matmul_backward_equals_xla(input_grad, monkeypatch):
    """Each dx of the matmul VJP, forced on shapes that 'auto' would not give it."""
    from sfs_jax.models import conv as conv_lib

    monkeypatch.setattr(conv_lib, "choose_input_grad", lambda *a: input_grad)
    for case in (CASES[1], CASES[2], CASES[4], CASES[-3]):
        test_conv2d_values_and_gradients_equal_xla(case, "matmul_vjp")


def test_choose_input_grad_by_shape():
    from sfs_jax.models.conv import choose_input_grad

    assert choose_input_grad((8, 32, 48, 64), (3, 3, 64, 64), (1, 1)) == "xla"
    assert choose_input_grad((8, 4, 6, 512), (3, 3, 512, 512), (1, 1)) == "col2im"
    assert choose_input_grad((8, 64, 96, 64), (3, 3, 64, 64), (2, 2)) == "col2im"
    assert choose_input_grad((8, 16, 24, 64), (1, 1, 64, 128), (1, 1)) == "col2im"


def test_choose_conv_by_shape():
    pad1 = ((1, 1), (1, 1))
    assert layers.choose_conv((4, 2, 3, 512), (3, 3, 512, 512), (1, 1), pad1) == "im2col"
    assert layers.choose_conv((4, 4, 6, 256), (3, 3, 256, 512), (2, 2), pad1) == "im2col"
    assert layers.choose_conv((4, 4, 6, 256), (3, 3, 256, 256), (1, 1), pad1) == "xla"
    assert layers.choose_conv((1, 80, 160, 256), (1, 1, 256, 256), (1, 1),
                              ((0, 0), (0, 0))) == "dot"
    assert layers.choose_conv((4, 2, 3, 8), (3, 3, 4, 8), (1, 1), pad1, groups=2) == "xla"
    with layers.conv_method("xla"):
        assert layers.choose_conv((4, 2, 3, 512), (3, 3, 512, 512), (1, 1), pad1) == "xla"
    with pytest.raises(ValueError, match="conv method"), layers.conv_method("fast"):
        pass


def test_choose_grads_by_cpu_and_map():
    from sfs_jax.models.conv import XLA_GRADS_MIN_PIXELS, choose_grads

    avx512, avx2 = frozenset({"AVX2", "AVX512F"}), frozenset({"AVX2"})
    k64, stem, generator = (3, 3, 64, 64), (7, 7, 3, 64), (3, 3, 11, 32)
    assert XLA_GRADS_MIN_PIXELS == 32 * 48
    assert choose_grads((8, 32, 48, 64), k64, "cpu", avx512) == "xla"
    assert choose_grads((8, 128, 192, 3), stem, "cpu", avx512) == "xla"
    assert choose_grads((8, 128, 192, 11), generator, "cpu", avx512) == "matmul"
    assert choose_grads((8, 16, 24, 128), (3, 3, 128, 128), "cpu", avx512) == "matmul"
    assert choose_grads((8, 32, 48, 64), k64, "cpu", avx2) == "matmul"
    assert choose_grads((8, 128, 192, 3), stem, "cpu", frozenset()) == "matmul"
    assert choose_grads((8, 128, 192, 3), stem, "gpu", avx512) == "matmul"


def _has_matmul_vjp(method, x_shape, k_shape, pad):
    with layers.conv_method(method):
        jaxpr = jax.make_jaxpr(lambda x, k: layers.conv2d(x, k, (1, 1), pad))(
            jnp.zeros(x_shape), jnp.zeros(k_shape))
    return "custom_vjp" in str(jaxpr)


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="the rule is the CPU's")
def test_auto_leaves_large_maps_to_xla_on_avx512_only(monkeypatch):
    """'auto' traces XLA's convolution (no custom VJP) for a 3×3 kernel to 64 channels on a
    40×40 map where AVX-512 is reported, and the matmul VJP on a 4×6 map, for a 1×1 kernel, for
    32 output channels, without AVX-512 and under 'matmul_grads'; values and both gradients equal
    XLA's every way."""
    from sfs_jax.models import conv as conv_lib

    pad, no_pad = ((1, 1), (1, 1)), ((0, 0), (0, 0))
    big, small, k3, k1 = (1, 40, 40, 4), (2, 4, 6, 4), (3, 3, 4, 64), (1, 1, 4, 64)
    monkeypatch.setattr(conv_lib, "cpu_features", lambda: frozenset({"AVX512F"}))
    assert not _has_matmul_vjp("auto", big, k3, pad)
    assert _has_matmul_vjp("auto", small, k3, pad)
    assert _has_matmul_vjp("auto", big, k1, no_pad)
    assert _has_matmul_vjp("auto", big, (3, 3, 4, 32), pad)  # narrow: DCRM's generator
    assert _has_matmul_vjp("matmul_grads", big, k3, pad)
    for x_shape in (big, small):
        test_conv2d_values_and_gradients_equal_xla((x_shape, k3, (1, 1), (1, 1), pad), "auto")
    monkeypatch.setattr(conv_lib, "cpu_features", lambda: frozenset({"AVX2"}))
    assert _has_matmul_vjp("auto", big, k3, pad)


def test_conv_method_from_environment():
    from sfs_jax.models.conv import method_from_env

    assert method_from_env({}) == "auto"
    assert method_from_env({"SFS_JAX_CONV": " matmul_grads "}) == "matmul_grads"
    with pytest.raises(ValueError, match="SFS_JAX_CONV='fast'"):
        method_from_env({"SFS_JAX_CONV": "fast"})


def test_conv_module_matches_flax_conv_parameters_and_outputs():
    """Same parameter names, shapes and initial values as nn.Conv, and the same outputs."""
    x = jax.random.normal(jax.random.key(1), (2, 2, 3, 8))
    ours = layers.Conv(16, (3, 3), padding=((1, 1), (1, 1)), use_bias=True)
    ref = nn.Conv(16, (3, 3), padding=((1, 1), (1, 1)), use_bias=True)
    v_ours = ours.init(jax.random.key(0), x)
    v_ref = ref.init(jax.random.key(0), x)
    assert jax.tree.structure(v_ours) == jax.tree.structure(v_ref)
    for a, b in zip(jax.tree.leaves(v_ours), jax.tree.leaves(v_ref), strict=True):
        np.testing.assert_array_equal(a, b)
    v_ref = jax.tree.map(lambda a: a + 0.1, v_ref)
    np.testing.assert_allclose(ours.apply(v_ref, x), ref.apply(v_ref, x), rtol=1e-5, atol=1e-5)


def test_unnamed_conv_keeps_flax_auto_names():
    class Block(nn.Module):
        @nn.compact
        def __call__(self, x):
            return layers.conv(4, 3)(layers.conv(4, 1)(x))

    v = Block().init(jax.random.key(0), jnp.zeros((1, 4, 4, 2)))
    assert sorted(v["params"]) == ["Conv_0", "Conv_1"]


def test_conv_bfloat16_compute():
    x = jax.random.normal(jax.random.key(1), (1, 2, 3, 8))
    m = layers.Conv(4, (3, 3), padding=((1, 1), (1, 1)), dtype=jnp.bfloat16)
    v = m.init(jax.random.key(0), x)
    y = m.apply(v, x)
    assert y.dtype == jnp.bfloat16
    assert v["params"]["kernel"].dtype == jnp.float32
    ref = _xla(x, v["params"]["kernel"], (1, 1), (1, 1), ((1, 1), (1, 1)))
    np.testing.assert_allclose(y.astype(jnp.float32), ref, rtol=0.05, atol=0.05)


@pytest.mark.parametrize("n,k,s", [(7, 3, 2), (8, 3, 2), (9, 1, 2), (10, 7, 1), (6, 7, 2)])
def test_same_padding_equals_flax_same(n, k, s):
    """Inception-FCN's 'SAME' convs become explicit (odd pixel last) without changing a value."""
    x = jnp.asarray(np.random.default_rng(1).standard_normal((1, n, n + 1, 3)), jnp.float32)
    flax_conv = nn.Conv(4, (k, k), (s, s), padding="SAME")
    params = flax_conv.init(jax.random.key(0), x)
    ours = layers.Conv(4, (k, k), (s, s), padding=layers.same_padding((n, n + 1), (k, k), (s, s)))
    np.testing.assert_allclose(ours.apply(params, x), flax_conv.apply(params, x), atol=1e-5)


@pytest.mark.parametrize("rows", [1, 2])
@pytest.mark.parametrize("case", CASES, ids=[str(c[0]) + str(c[1][:2]) for c in CASES])
def test_weight_grad_in_bands_equals_xla(case, rows):
    """dW summed band by band (full bands in the loop, the remainder after it) is XLA's."""
    from sfs_jax.models import conv as conv_lib

    _, ks, strides, dilation, padding = case
    x, k, rng = _inputs(case, 1)
    out, pullback = jax.vjp(lambda k: _xla(x, k, strides, dilation, padding), k)
    dy = jnp.asarray(rng.standard_normal(out.shape), jnp.float32)
    (ref,) = pullback(dy)
    got = conv_lib.weight_grad_bands(x, dy, ks[:2], strides, dilation, padding, rows)
    assert got.dtype == jnp.float32
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-4)


def test_weight_grad_in_bands_sums_bfloat16_in_float32():
    from sfs_jax.models import conv as conv_lib

    rng = np.random.default_rng(2)
    x = jnp.asarray(rng.standard_normal((2, 12, 10, 3)), jnp.bfloat16)
    dy = jnp.asarray(rng.standard_normal((2, 12, 10, 8)), jnp.bfloat16)
    pad = ((1, 1), (1, 1))
    got = conv_lib.weight_grad_bands(x, dy, (3, 3), (1, 1), (1, 1), pad, 5)
    ref = conv_lib.weight_grad_taps(x.astype(jnp.float32), dy.astype(jnp.float32), (3, 3),
                                    (1, 1), (1, 1), pad)
    assert got.dtype == jnp.float32
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-4)


def test_choose_weight_grad_bands_only_large_maps():
    from sfs_jax.models import conv as conv_lib

    # DCRM's generator at the study's size: 8×128×192×32 float32 = 24 MB of dy, 192 KB a row.
    assert conv_lib.choose_weight_grad((8, 128, 192, 32), 4, backend="cpu") == 5
    assert conv_lib.choose_weight_grad((8, 64, 96, 64), 4, backend="cpu") == 5  # the stem's
    assert conv_lib.choose_weight_grad((4, 32, 48, 64), 4, backend="cpu") == 0  # 1.5 MB
    assert conv_lib.choose_weight_grad((8, 32, 48, 64), 4, backend="cpu") == 0  # 3 MB
    assert conv_lib.choose_weight_grad((1, 4, 4096, 512), 4, backend="cpu") == 1  # 8 MB a row
    assert conv_lib.choose_weight_grad((8, 128, 192, 32), 4, backend="gpu") == 0


def test_weight_grad_in_bands_with_uneven_padding_and_float16():
    """Padding as same_padding gives at stride 2 ((0, 1) on the band axis), float16 inputs."""
    from sfs_jax.models import conv as conv_lib

    rng = np.random.default_rng(3)
    x = rng.standard_normal((2, 10, 9, 4)).astype(np.float32)
    pad = ((0, 1), (1, 0))
    out, pullback = jax.vjp(lambda k: _xla(jnp.asarray(x), k, (2, 2), (1, 1), pad),
                            jnp.zeros((3, 3, 4, 6), jnp.float32))
    dy = rng.standard_normal(out.shape).astype(np.float32)
    (ref,) = pullback(jnp.asarray(dy))
    got = conv_lib.weight_grad_bands(jnp.asarray(x), jnp.asarray(dy), (3, 3), (2, 2), (1, 1),
                                     pad, 2)
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-4)
    half = conv_lib.weight_grad_bands(jnp.asarray(x, jnp.float16), jnp.asarray(dy, jnp.float16),
                                      (3, 3), (2, 2), (1, 1), pad, 2)
    assert half.dtype == jnp.float32
    np.testing.assert_allclose(half, ref, rtol=2e-2, atol=5e-2)


def test_weight_grad_in_bands_under_shard_map_with_vma_checks():
    """The banded loop's carry varies over devices as its bands do (check_vma on)."""
    from jax.sharding import Mesh, PartitionSpec

    from sfs_jax.models import conv as conv_lib

    mesh = Mesh(np.array(jax.devices()[:1]), ("data",))
    rng = np.random.default_rng(4)
    x = jnp.asarray(rng.standard_normal((2, 6, 5, 3)), jnp.float32)
    dy = jnp.asarray(rng.standard_normal((2, 6, 5, 4)), jnp.float32)
    pad = ((1, 1), (1, 1))

    def local(x, dy):
        dw = conv_lib.weight_grad_bands(x, dy, (3, 3), (1, 1), (1, 1), pad, 2)
        return jax.lax.psum(dw, "data")

    sharded = jax.shard_map(local, mesh=mesh, in_specs=PartitionSpec("data"),
                            out_specs=PartitionSpec(), check_vma=True)
    ref = conv_lib.weight_grad_taps(x, dy, (3, 3), (1, 1), (1, 1), pad)
    np.testing.assert_allclose(jax.jit(sharded)(x, dy), ref, rtol=1e-5, atol=1e-4)


def test_bands_in_the_vjp_equal_xla(monkeypatch):
    """The matmul VJP with dW forced into 2-row bands, both input gradients."""
    from sfs_jax.models import conv as conv_lib

    monkeypatch.setattr(conv_lib, "choose_weight_grad", lambda *a: 2)
    for input_grad in ("xla", "col2im"):
        monkeypatch.setattr(conv_lib, "choose_input_grad", lambda *a, g=input_grad: g)
        for case in (CASES[1], CASES[2], CASES[4], CASES[-3]):
            test_conv2d_values_and_gradients_equal_xla(case, "matmul_vjp")
