"""torchvision ResNet-18 state_dict → our backbone: same features; clear errors on bad files."""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from sfs_jax import models
from sfs_jax.models import weights
from sfs_jax.models.resnet import ResNet

torch = pytest.importorskip("torch")
tnn = torch.nn
H, W = 64, 80


# ------------------------------------------------ torchvision's ResNet-18, module names verbatim
class TorchBasicBlock(tnn.Module):
    def __init__(self, cin: int, cout: int, stride: int):
        super().__init__()
        self.conv1 = tnn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = tnn.BatchNorm2d(cout)
        self.relu = tnn.ReLU()
        self.conv2 = tnn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = tnn.BatchNorm2d(cout)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = tnn.Sequential(tnn.Conv2d(cin, cout, 1, stride, bias=False),
                                             tnn.BatchNorm2d(cout))
        self.pre = None

    def forward(self, x):
        y = self.bn2(self.conv2(self.relu(self.bn1(self.conv1(x)))))
        self.pre = y + (x if self.downsample is None else self.downsample(x))
        return self.relu(self.pre)


class TorchResNet18(tnn.Module):
    def __init__(self):
        super().__init__()
        self.conv1 = tnn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = tnn.BatchNorm2d(64)
        self.relu = tnn.ReLU()
        self.maxpool = tnn.MaxPool2d(3, 2, 1)
        cin = 64
        for i, cout in enumerate((64, 128, 256, 512), start=1):
            stride = 1 if i == 1 else 2
            setattr(self, f"layer{i}", tnn.Sequential(TorchBasicBlock(cin, cout, stride),
                                                      TorchBasicBlock(cout, cout, 1)))
            cin = cout
        self.avgpool = tnn.AdaptiveAvgPool2d(1)
        self.fc = tnn.Linear(512, 1000)

    def features(self, x):
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        out = {}
        for i, stride in enumerate((4, 8, 16, 32), start=1):
            layer = getattr(self, f"layer{i}")
            x = layer(x)
            out[f"s{stride}"] = x
            out[f"pre_s{stride}"] = layer[-1].pre
        return out


@pytest.fixture(scope="module")
def torch_model():
    torch.manual_seed(0)
    model = TorchResNet18()
    with torch.no_grad():  # random BN affine and running statistics, so every tensor matters
        for m in model.modules():
            if isinstance(m, tnn.BatchNorm2d):
                m.weight.uniform_(0.5, 1.5)
                m.bias.normal_(0, 0.2)
                m.running_mean.normal_(0, 0.2)
                m.running_var.uniform_(0.5, 2.0)
    return model.eval()


@pytest.fixture(scope="module")
def checkpoints(torch_model, tmp_path_factory) -> dict[str, Path]:
    from safetensors.numpy import save_file

    root = tmp_path_factory.mktemp("ckpt")
    state = torch_model.state_dict()
    assert "fc.weight" in state and "bn1.num_batches_tracked" in state  # both must be tolerated
    arrays = {k: v.numpy() for k, v in state.items()}
    paths = {"pth": root / "r18.pth", "npz": root / "r18.npz",
             "safetensors": root / "r18.safetensors"}
    torch.save(state, paths["pth"])
    np.savez(paths["npz"], **arrays)
    save_file(arrays, str(paths["safetensors"]))
    return paths


def _backbone_shapes(depth: int = 18):
    x = jax.ShapeDtypeStruct((1, H, W, 3), jnp.float32)
    return jax.eval_shape(ResNet(depth).init, jax.random.key(0), x)


def _rel(a, b) -> float:
    return float(np.linalg.norm(np.asarray(a) - b) / np.linalg.norm(b))


@pytest.fixture(scope="module")
def jax_forward():
    return jax.jit(lambda v, x: ResNet(18).apply(v, x))


@pytest.mark.parametrize("fmt", ["pth", "npz", "safetensors"])
def test_loaded_backbone_matches_torch_features(fmt, torch_model, checkpoints, jax_forward):
    x = np.random.default_rng(1).standard_normal((2, 3, H, W)).astype(np.float32)
    with torch.no_grad():
        want = {k: v.permute(0, 2, 3, 1).numpy() for k, v in
                torch_model.features(torch.from_numpy(x)).items()}
    variables = weights.load_torchvision_resnet(checkpoints[fmt], _backbone_shapes(), depth=18)
    got = jax_forward(variables, jnp.asarray(x.transpose(0, 2, 3, 1)))
    assert set(got) == set(want)
    for key in want:
        assert got[key].shape == want[key].shape, key
        assert _rel(got[key], want[key]) <= 1e-4, key


def test_state_dict_mapping_transposes_kernels(torch_model):
    state = {k: v.numpy() for k, v in torch_model.state_dict().items()}
    variables = weights.load_torchvision_resnet(state, _backbone_shapes())
    k = np.asarray(variables["params"]["layer2_0"]["downsample_conv"]["kernel"])
    np.testing.assert_array_equal(k, state["layer2.0.downsample.0.weight"].transpose(2, 3, 1, 0))
    np.testing.assert_array_equal(np.asarray(variables["batch_stats"]["bn1"]["var"]),
                                  state["bn1.running_var"])


def test_one_error_names_missing_unexpected_and_wrong_shape_keys(torch_model, tmp_path):
    state = {k: v.numpy() for k, v in torch_model.state_dict().items()}
    del state["layer3.1.bn2.running_var"]
    state["layer5.0.conv1.weight"] = np.zeros((1, 1, 1, 1), np.float32)
    state["layer1.0.conv1.weight"] = np.zeros((64, 64, 1, 1), np.float32)
    path = tmp_path / "broken.npz"
    np.savez(path, **state)
    with pytest.raises(ValueError) as err:
        weights.load_torchvision_resnet(path, _backbone_shapes())
    msg = str(err.value)
    for part in ("broken.npz", "missing keys: layer3.1.bn2.running_var",
                 "unexpected keys: layer5.0.conv1.weight",
                 "layer1.0.conv1.weight: expected (64, 64, 3, 3), got (64, 64, 1, 1)"):
        assert part in msg


def test_depth_mismatch_is_reported(torch_model):
    state = {k: v.numpy() for k, v in torch_model.state_dict().items()}
    with pytest.raises(ValueError, match=r"missing keys: .*layer1\.2\.bn1\.bias"):
        weights.load_torchvision_resnet(state, _backbone_shapes(34), depth=34)
    with pytest.raises(ValueError, match="not a resnet34"):
        weights.load_torchvision_resnet(state, _backbone_shapes(18), depth=34)


def test_file_errors(tmp_path, checkpoints, monkeypatch):
    with pytest.raises(FileNotFoundError, match="nope.pth"):
        weights.read_state_dict(tmp_path / "nope.pth")
    odd = tmp_path / "weights.bin"
    odd.write_bytes(b"x")
    with pytest.raises(ValueError, match="weights.bin.*unsupported"):
        weights.read_state_dict(odd)
    corrupt = tmp_path / "corrupt.npz"
    corrupt.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="corrupt.npz"):
        weights.read_state_dict(corrupt)
    monkeypatch.setitem(sys.modules, "torch", None)  # as if torch were not installed
    with pytest.raises(ImportError, match="needs PyTorch"):
        weights.read_state_dict(checkpoints["pth"])
    assert "conv1.weight" in weights.read_state_dict(checkpoints["safetensors"])


def _model_shapes(name: str):
    model = models.create(name, 5, dcrm={"pool": 4})
    x = jax.ShapeDtypeStruct((1, H, W, 3), jnp.uint8)
    return jax.eval_shape(model.init, jax.random.key(0), x)


@pytest.mark.parametrize("name", ["bisenet", "swiftnet"])
def test_load_into_whole_model_and_apply_pretrained(name, checkpoints, torch_model, jax_forward):
    """The ResNet inside a whole model, loaded both ways (``load_backbone_weights`` and the
    trainer's ``apply_pretrained``), computes torchvision's features; nothing else changes."""
    variables = _model_shapes(name)
    assert weights.find_backbone_paths(variables["params"]) == [("net", "backbone")]
    loaded = weights.load_backbone_weights(variables, checkpoints["npz"])
    config = ml_collections.ConfigDict({"name": name, "backbone": "resnet18", "pretrained": ""})
    assert weights.apply_pretrained(variables, config) is variables
    config.pretrained = str(checkpoints["safetensors"])
    applied = weights.apply_pretrained(variables, config)

    x = np.random.default_rng(2).standard_normal((1, 3, H, W)).astype(np.float32)
    with torch.no_grad():
        want = {k: v.permute(0, 2, 3, 1).numpy() for k, v in
                torch_model.features(torch.from_numpy(x)).items()}
    for tree in (loaded, applied):
        backbone = {c: tree[c]["net"]["backbone"] for c in ("params", "batch_stats")}
        got = jax_forward(backbone, jnp.asarray(x.transpose(0, 2, 3, 1)))
        for key in ("s4", "s32", "pre_s16"):
            assert _rel(got[key], want[key]) <= 1e-4, key
        assert tree["params"]["dcrm"] is variables["params"]["dcrm"]  # the rest is untouched
        assert tree["params"]["net"]["backbone"]["conv1"]["kernel"].dtype == jnp.float32
    with pytest.raises(ValueError, match="no params at backbone path 'net/encoder'"):
        weights.load_backbone_weights(variables, checkpoints["npz"], ("net", "encoder"))
