"""DCRM's gradients and training mode against a PyTorch DCRM written here, and its bfloat16
forward with non-zero weights against float32.

The PyTorch module follows DESIGN.md's DCRM: 3×3 ConvBNReLU generator, 1×1 conv (with bias) to C·C,
PUDF = ``max_pool2d(S, S, ceil_mode=True)`` (partial windows take the max of their real pixels) and
bilinear ``align_corners=False`` upsampling, the per-pixel C×C mat-vec, ASN, skip. Float64 on
both sides: gradients w.r.t. the scores ``z`` and every parameter agree to 1e-9, in eval mode and
in training mode (batch statistics), where the running statistics must update like PyTorch's too.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfs_jax.models.dcrm import DCRM

torch = pytest.importorskip("torch")
F = torch.nn.functional

B, H, W, C, S, HIDDEN = 2, 13, 17, 5, 5, (6,)  # partial bottom/right pooling windows


class TorchDCRM(torch.nn.Module):
    def __init__(self, c: int, hidden=HIDDEN, pool: int = S, asn: bool = True):
        super().__init__()
        layers, cin = [], c
        for width in hidden:
            layers += [torch.nn.Conv2d(cin, width, 3, 1, 1, bias=False),
                       torch.nn.BatchNorm2d(width), torch.nn.ReLU()]
            cin = width
        self.generator = torch.nn.Sequential(*layers)
        self.gen_out = torch.nn.Conv2d(cin, c * c, 1, bias=True)
        self.c, self.pool, self.asn = c, pool, asn

    def forward(self, z):  # NCHW
        b, c, h, w = z.shape
        p = F.max_pool2d(z, self.pool, self.pool, ceil_mode=True)
        p = F.interpolate(p, size=(h, w), mode="bilinear", align_corners=False)
        filt = self.gen_out(self.generator(z)).reshape(b, c, c, h, w)
        t = torch.einsum("bijhw,bjhw->bihw", filt, p)
        if self.asn:
            t = t - t.mean(1, keepdim=True)
        return z + t


def _variables(seed: int) -> dict:
    """Random float64 DCRM variables (non-zero generator output, non-trivial BN statistics)."""
    rng = np.random.default_rng(seed)
    shapes = jax.eval_shape(DCRM(C, pool=S, hidden=HIDDEN).init, jax.random.key(0),
                            jnp.zeros((B, H, W, C)))

    def fill(path, s):
        name = path[-1].key
        if name == "var":
            return rng.uniform(0.5, 2.0, s.shape)
        if name == "scale":
            return rng.uniform(0.5, 1.5, s.shape)
        return rng.normal(0.0, 0.3, s.shape)

    return jax.tree_util.tree_map_with_path(fill, shapes)


def _torch_twin(variables: dict) -> TorchDCRM:
    p, s = variables["params"], variables["batch_stats"]
    net = TorchDCRM(C).double()
    g = p["gen_0"]
    state = {
        "generator.0.weight": g["Conv_0"]["kernel"].transpose(3, 2, 0, 1),
        "generator.1.weight": g["BatchNorm_0"]["scale"],
        "generator.1.bias": g["BatchNorm_0"]["bias"],
        "generator.1.running_mean": s["gen_0"]["BatchNorm_0"]["mean"],
        "generator.1.running_var": s["gen_0"]["BatchNorm_0"]["var"],
        "generator.1.num_batches_tracked": np.array(0),
        "gen_out.weight": p["gen_out"]["kernel"].transpose(3, 2, 0, 1),
        "gen_out.bias": p["gen_out"]["bias"],
    }
    net.load_state_dict({k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in state.items()})
    return net


def _flax_grad_of(tgrad: dict) -> dict:
    """Torch parameter gradients laid out like our params tree (NumPy)."""
    g = {k: v.numpy() for k, v in tgrad.items()}
    return {"gen_0": {"Conv_0": {"kernel": g["generator.0.weight"].transpose(2, 3, 1, 0)},
                      "BatchNorm_0": {"scale": g["generator.1.weight"],
                                      "bias": g["generator.1.bias"]}},
            "gen_out": {"kernel": g["gen_out.weight"].transpose(2, 3, 1, 0),
                        "bias": g["gen_out.bias"]}}


@pytest.mark.parametrize("train", [False, True])
def test_gradients_and_train_mode_match_torch(train):
    rng = np.random.default_rng(1)
    z = rng.normal(0, 3.0, (B, H, W, C))
    r = rng.normal(size=(B, H, W, C))  # loss = Σ r·out: every output element matters
    variables = _variables(2)
    module = DCRM(C, pool=S, hidden=HIDDEN, dtype=jnp.float64)

    def loss(params, z):
        v = {"params": params, "batch_stats": variables["batch_stats"]}
        if train:
            out, upd = module.apply(v, z, True, mutable=["batch_stats"])
        else:
            out, upd = module.apply(v, z, False), {"batch_stats": variables["batch_stats"]}
        return jnp.sum(out * r), (out, upd["batch_stats"])

    with jax.enable_x64(True):
        (_, (out, new_stats)), (g_params, g_z) = jax.jit(
            jax.value_and_grad(loss, argnums=(0, 1), has_aux=True))(variables["params"], z)
        out, new_stats, g_params, g_z = jax.device_get((out, new_stats, g_params, g_z))

    net = _torch_twin(variables).train(train)
    tz = torch.from_numpy(np.ascontiguousarray(z.transpose(0, 3, 1, 2))).requires_grad_(True)
    tout = net(tz)
    (tout * torch.from_numpy(np.ascontiguousarray(r.transpose(0, 3, 1, 2)))).sum().backward()

    np.testing.assert_allclose(out, tout.detach().numpy().transpose(0, 2, 3, 1), atol=1e-10)
    assert np.abs(out - z).max() > 0.1  # the module is far from its identity initialisation
    np.testing.assert_allclose(g_z, tz.grad.numpy().transpose(0, 2, 3, 1), rtol=1e-9, atol=1e-9)
    want = _flax_grad_of({k: p.grad for k, p in net.named_parameters()})
    flat_got = jax.tree_util.tree_flatten_with_path(g_params)[0]
    assert len(flat_got) == len(jax.tree.leaves(want)) == 5
    for path, got in flat_got:
        ref = want
        for k in path:
            ref = ref[k.key]
        assert np.abs(ref).max() > 1e-3, jax.tree_util.keystr(path)
        np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-9,
                                   err_msg=jax.tree_util.keystr(path))
    bn = net.generator[1]
    new = new_stats["gen_0"]["BatchNorm_0"]
    np.testing.assert_allclose(new["mean"], bn.running_mean.numpy(), atol=1e-12)
    if train:  # Flax averages the biased batch variance, PyTorch the unbiased one
        n = B * H * W
        old = variables["batch_stats"]["gen_0"]["BatchNorm_0"]["var"]
        np.testing.assert_allclose(new["var"] - 0.9 * old,
                                   (bn.running_var.numpy() - 0.9 * old) * (n - 1) / n, rtol=1e-9)
        assert np.abs(new["mean"] - variables["batch_stats"]["gen_0"]["BatchNorm_0"]["mean"]
                      ).max() > 1e-3
    else:
        np.testing.assert_array_equal(new["var"], bn.running_var.numpy())


def test_numerical_gradient_through_the_pooled_maxima():
    """A central finite difference on single entries of ``z``: one pooled window's maximum (its
    gradient flows through PUDF's pool and upsampling too) and a non-maximum in the same window."""
    rng = np.random.default_rng(3)
    z = rng.normal(0, 3.0, (1, H, W, C))
    r = rng.normal(size=z.shape)
    variables = _variables(4)
    module = DCRM(C, pool=S, hidden=HIDDEN, dtype=jnp.float64)
    with jax.enable_x64(True):
        f = jax.jit(lambda z: jnp.sum(module.apply(variables, z) * r))
        g = np.asarray(jax.grad(f)(z))
        window = z[0, :S, :S, 0]
        iy, ix = np.unravel_index(np.argmax(window), window.shape)
        jy, jx = np.unravel_index(np.argmin(window), window.shape)
        eps = 1e-6
        for y, x in ((iy, ix), (jy, jx)):
            dz = np.zeros_like(z)
            dz[0, y, x, 0] = eps
            fd = (float(f(z + dz)) - float(f(z - dz))) / (2 * eps)
            assert g[0, y, x, 0] == pytest.approx(fd, rel=1e-6, abs=1e-6)


def test_bfloat16_with_nonzero_weights_is_close_to_float32():
    """bf16 compute (8-bit significand, relative rounding 2⁻⁹ ≈ 0.2 %) through a 3×3 conv, a 1×1
    conv to C² and a C-term mat-vec: the adjustment σ(T) stays within 3 % of its own largest
    magnitude of the float32 one (measured: 0.75 %), and the output keeps z exactly where
    the adjustment is zero, in float32."""
    rng = np.random.default_rng(5)
    z = jnp.asarray(rng.normal(0, 3.0, (B, H, W, C)), jnp.float32)
    variables = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), _variables(6))
    out32 = np.asarray(jax.jit(DCRM(C, pool=S, hidden=HIDDEN).apply)(variables, z))
    out16 = jax.jit(DCRM(C, pool=S, hidden=HIDDEN, dtype=jnp.bfloat16).apply)(variables, z)
    assert out16.dtype == jnp.float32
    adj32 = out32 - np.asarray(z)
    adj16 = np.asarray(out16) - np.asarray(z)
    scale = np.abs(adj32).max()
    assert scale > 1.0  # a real adjustment, not the identity
    err = np.abs(adj16 - adj32).max() / scale
    assert 0 < err <= 0.03, err
    assert np.abs(adj16.sum(-1)).max() <= 0.03 * scale  # ASN still (nearly) cancels in bf16
