import json

import numpy as np
import pytest

from sfs_jax import data
from sfs_jax.config import apply_overrides, base_config


def _cfg(**kw):
    values = {"data.synthetic_size": (48, 64), "data.crop": (32, 48), "data.batch_size": 4,
              "data.synthetic_count": 12}
    values.update({f"data.{k}": v for k, v in kw.items()})
    return apply_overrides(base_config(), values).data


class IndexSource:
    """Record i is an image filled with i: batches reveal which records they hold."""

    def __init__(self, n, size=(4, 6)):
        self.n, self.size = n, size

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        i = int(i)
        return {"image": np.full((*self.size, 3), i, np.uint8),
                "label": np.full(self.size, i % 11, np.uint8), "name": str(i)}


def _ids(batch):
    return batch["image"][:, 0, 0, 0].tolist()


def _plain_cfg(batch=4):
    return _cfg(crop=(4, 6), scale_range=(1.0, 1.0), flip=0.0, batch_size=batch)


def _same(a, b):
    return all(np.array_equal(x["image"], y["image"]) and np.array_equal(x["label"], y["label"])
               for x, y in zip(a, b, strict=True))


def test_batches_shapes_dtypes_and_length():
    loader = data.make_train_loader(_cfg(), seed=0, num_steps=3)
    batches = list(loader)
    assert len(batches) == 3 == len(loader)
    for b in batches:
        assert set(b) == {"image", "label"}
        assert b["image"].shape == (4, 32, 48, 3) and b["image"].dtype == np.uint8
        assert b["label"].shape == (4, 32, 48) and b["label"].dtype == np.int32
        assert set(np.unique(b["label"]).tolist()) <= set(range(11)) | {255}
    assert loader.get_state()["step"] == 3
    assert list(loader) == []  # exhausted


def test_epochs_are_shuffled_permutations():
    src = IndexSource(10)
    loader = data.make_train_loader(_plain_cfg(batch=5), seed=3, num_steps=6, source=src)
    ids = [i for b in loader for i in _ids(b)]
    epochs = [ids[k:k + 10] for k in (0, 10, 20)]
    for e in epochs:
        assert sorted(e) == list(range(10))
    assert epochs[0] != epochs[1] != epochs[2] and epochs[0] != list(range(10))
    again = [i for b in data.make_train_loader(_plain_cfg(batch=5), seed=3, num_steps=6,
                                               source=src) for i in _ids(b)]
    other = [i for b in data.make_train_loader(_plain_cfg(batch=5), seed=4, num_steps=6,
                                               source=src) for i in _ids(b)]
    assert again == ids and other != ids


def test_restored_loader_continues_with_same_batches():
    cfg = _cfg()
    full = list(data.make_train_loader(cfg, seed=1, num_steps=5))
    first = data.make_train_loader(cfg, seed=1, num_steps=5)
    head = [next(first), next(first)]
    state = json.loads(json.dumps(first.get_state()))  # as stored in a checkpoint
    assert _same(head, full[:2])
    resumed = data.make_train_loader(cfg, seed=1, num_steps=5)
    resumed.set_state(state)
    assert _same(list(resumed), full[2:])
    wrong = data.make_train_loader(cfg, seed=2, num_steps=5)
    with pytest.raises(ValueError, match="seed"):
        wrong.set_state(state)


def test_host_shards_partition_the_global_batch():
    src = IndexSource(9)
    cfg = _plain_cfg(batch=6)
    single = list(data.make_train_loader(cfg, seed=0, num_steps=4, source=src))
    hosts = [list(data.make_train_loader(cfg, seed=0, num_steps=4, process_index=p,
                                         process_count=3, source=src)) for p in range(3)]
    for step, whole in enumerate(single):
        parts = [h[step] for h in hosts]
        assert all(p["image"].shape[0] == 2 for p in parts)
        np.testing.assert_array_equal(np.concatenate([p["image"] for p in parts]), whole["image"])
    # with augmentation too: rows are the same records with the same random draws
    aug = _cfg()
    whole = next(data.make_train_loader(aug, seed=5, num_steps=1))
    parts = [next(data.make_train_loader(aug, seed=5, num_steps=1, process_index=p,
                                         process_count=2)) for p in range(2)]
    np.testing.assert_array_equal(np.concatenate([p["label"] for p in parts]), whole["label"])
    with pytest.raises(ValueError, match="divisible"):
        data.make_train_loader(aug, seed=0, num_steps=1, process_count=3)


def test_same_batches_with_0_and_2_workers_and_state_across_worker_counts():
    base = list(data.make_train_loader(_cfg(), seed=7, num_steps=5))
    loader = data.make_train_loader(_cfg(num_workers=2), seed=7, num_steps=5)
    head = [next(loader) for _ in range(3)]
    state = loader.get_state()
    loader.close()
    assert _same(head, base[:3])
    resumed = data.make_train_loader(_cfg(num_workers=0), seed=7, num_steps=5)
    resumed.set_state(state)
    assert _same(list(resumed), base[3:])


def test_eval_batches_synthetic_and_fixed_size():
    cfg = _cfg(batch_size=4)
    batches = list(data.eval_batches(cfg, "val"))  # 12 // 4 = 3 val scenes, one size
    assert [len(b["name"]) for b in batches] == [3]
    assert batches[0]["image"].shape == (3, 48, 64, 3) and batches[0]["label"].dtype == np.int32
    src = data.build_source(cfg, "val")
    np.testing.assert_array_equal(batches[0]["label"][1], src[1]["label"])
    hosts = [list(data.eval_batches(cfg, "val", process_index=p, process_count=2))
             for p in range(2)]
    names = sorted(n for h in hosts for b in h for n in b["name"] if n is not None)
    assert names == sorted(batches[0]["name"])
    # 3 scenes on 2 hosts: both yield batches of the same sizes; host 1 pads with an ignored image
    assert [len(b["name"]) for b in hosts[0]] == [len(b["name"]) for b in hosts[1]] == [2]
    pad = hosts[1][0]
    assert pad["name"][1] is None and np.all(pad["label"][1] == 255)
    resized = list(data.eval_batches(_cfg(eval_size=(24, 32)), "test", batch_size=2))
    assert [b["image"].shape for b in resized] == [(2, 24, 32, 3), (1, 24, 32, 3)]
    assert list(data.eval_batches(cfg, "val", num_images=1))[0]["name"] == [src[0]["name"]]


def test_eval_batches_variable_sizes_batch_one():
    class Mixed(IndexSource):
        def __getitem__(self, i):
            size = (4 + i, 6)
            return {"image": np.zeros((*size, 3), np.uint8), "label": np.zeros(size, np.uint8),
                    "name": f"m{i}"}

    batches = list(data.eval_batches(_cfg(), "val", source=Mixed(3)))
    assert [b["image"].shape[:2] for b in batches] == [(1, 4), (1, 5), (1, 6)]
