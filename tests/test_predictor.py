"""The Predictor on a tiny trained workdir: the model's own ids, batch = single frames, BGR input,
explicit compile cache, resizing to the network resolution and back, traversability."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _fixtures import SIZE, scenes, tiny_predictor

from sfs_jax.deploy.predictor import Predictor, resize_nearest


@pytest.fixture(scope="module")
def predictor() -> Predictor:
    return tiny_predictor()


@pytest.fixture(scope="module")
def images() -> np.ndarray:
    return scenes(2)[0]


@pytest.fixture(scope="module")
def direct_logits(predictor, images) -> np.ndarray:
    """The model applied directly, outside the predictor."""
    return np.asarray(jax.jit(lambda v, x: predictor.model.apply(v, x, train=False))(
        predictor.variables, images))


def test_from_workdir_restores_the_trained_checkpoint(predictor):
    assert predictor.info["step"] == 2 and predictor.info["checkpoint"] == "best"
    assert predictor.class_table.name == "sfs" and predictor.num_classes == 11
    assert predictor.resize_to is None  # the tiny run sets no eval_size / train_resize


def test_ids_and_scores_match_the_model_applied_directly(predictor, images, direct_logits):
    ids, scores = predictor.predict(images, return_scores=True)
    assert ids.shape == images.shape[:3] and ids.dtype == np.uint8
    assert scores.shape == (*images.shape[:3], 11) and scores.dtype == np.float32
    np.testing.assert_array_equal(ids, direct_logits.argmax(-1))
    z = direct_logits - direct_logits.max(-1, keepdims=True)
    softmax = np.exp(z) / np.exp(z).sum(-1, keepdims=True)  # NumPy reference
    np.testing.assert_allclose(scores, softmax, atol=1e-6)
    np.testing.assert_allclose(scores.sum(-1), 1.0, atol=1e-5)


def test_batch_and_single_frames_agree(predictor, images):
    batch, _ = predictor.predict(images, return_scores=True)
    for i in range(len(images)):
        single = predictor.predict(images[i])
        assert single.shape == images.shape[1:3]
        np.testing.assert_array_equal(single, batch[i])


def test_bgr_float_input_is_flipped_to_rgb(predictor, images, direct_logits):
    # BGR channel order and float pixels on the 0..255 scale, in one compiled signature
    bgr = np.ascontiguousarray(images[..., ::-1]).astype(np.float32)
    ids = predictor.predict(bgr, color="bgr")
    np.testing.assert_array_equal(ids, direct_logits.argmax(-1))
    assert ("bgr" in {k[2] for k in predictor.cache_keys}
            and "float32" in {k[1] for k in predictor.cache_keys})


def test_compile_cache_is_keyed_by_signature():
    base = tiny_predictor()
    p = Predictor(base.model, base.variables, base.class_table)  # fresh, empty cache
    assert p.cache_keys == ()
    frame = scenes(1)[0][0]
    first = p.predict(frame)
    fn = p.compile((1, *SIZE, 3))
    np.testing.assert_array_equal(p.predict(frame[None])[0], first)  # same [1, h, w, 3] call
    assert p.cache_keys == (((1, *SIZE, 3), "uint8", "rgb", None, False),)
    assert p.compile((1, *SIZE, 3)) is fn


def test_resize_to_network_resolution_and_back(predictor):
    frame = scenes(1, size=(45, 61))[0]
    ids = predictor.predict(frame, resize_to=SIZE)
    assert ids.shape == (1, 45, 61)
    # reference: bilinear resize (rounded to uint8), the network at 32×48, nearest back up
    small = np.asarray(jnp.clip(jnp.round(jax.image.resize(
        frame.astype(np.float32), (1, *SIZE, 3), "bilinear")), 0, 255).astype(jnp.uint8))
    low = predictor.predict(small[0])  # checked against the model itself above
    rows = np.minimum(((np.arange(45) + 0.5) * SIZE[0] / 45).astype(int), SIZE[0] - 1)
    cols = np.minimum(((np.arange(61) + 0.5) * SIZE[1] / 61).astype(int), SIZE[1] - 1)
    np.testing.assert_array_equal(ids[0], low[rows][:, cols])


@pytest.mark.parametrize("src, dst", [((7, 9), (16, 20)), ((16, 20), (7, 9)), ((5, 5), (5, 11))])
def test_resize_nearest_matches_pytorch_nearest_exact(src, dst):
    torch = pytest.importorskip("torch")
    ids = np.random.default_rng(0).integers(0, 11, (2, *src)).astype(np.int32)
    got = np.asarray(resize_nearest(jnp.asarray(ids), dst))
    ref = torch.nn.functional.interpolate(torch.from_numpy(ids[:, None].astype(np.float32)),
                                          size=dst, mode="nearest-exact")[:, 0].numpy()
    np.testing.assert_array_equal(got, ref.astype(np.int32))


def test_traversability_and_summary_values(predictor):
    """Hand-made ids through the predictor's default policy (configs/traversability.yaml): the
    map and the per-band fractions are the values worked out by hand."""
    ids = np.array([[3, 1, 7, 255],   # sidewalk, asphalt, grass, ignored
                    [9, 10, 0, 12],   # traversable curb, non-traversable curb, non-trav., unknown
                    [2, 2, 4, 4],     # crosswalk ×2, indoor floor ×2
                    [1, 7, 9, 5]],    # asphalt, grass, traversable curb, braille block
                   np.int32)
    tmap = predictor.traversability(ids)
    np.testing.assert_array_equal(tmap, [[2, 0, 1, 255], [2, 0, 0, 255], [2, 2, 2, 2],
                                         [0, 1, 2, 2]])
    s = predictor.summarize(ids, bands=2)  # rows 2-3, columns 0-1 and 2-3
    assert s["traversable"] == [0.5, 1.0]
    assert s["caution"] == [0.25, 0.0]
    assert s["not_traversable"] == [0.25, 0.0]
    assert s["best_band"] == 1


def test_bad_inputs_are_refused(predictor, images):
    with pytest.raises(ValueError, match="H×W×3"):
        predictor.predict(images[0, ..., 0])
    with pytest.raises(ValueError, match="color"):
        predictor.predict(images, color="hsv")
    with pytest.raises(ValueError, match="uint8"):
        predictor.predict(images.astype(np.int64))
    with pytest.raises(ValueError, match="resize_to"):
        predictor.predict(images, resize_to=(0, 4))
