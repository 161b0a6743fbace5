"""Where the pure step runs: one place that lays state and data out on devices and compiles steps.

The trainer only talks to an :class:`Engine`: ``put_state``/``put_batch`` move host data onto the
device mesh, ``train_step``/``eval_step`` are the compiled pure steps of :mod:`sfs_jax.step`, and
``get_state`` brings back one copy of the state (for checkpoints, or to restore onto any number of
devices). Three ways of running the same step, chosen by ``parallel.mode``:

- ``'jit'`` (default): ``jax.jit`` over a one-axis ``('data',)`` mesh, batch sharded on 'data',
  state replicated; XLA inserts the collectives (BatchNorm sees the global batch).
- ``'shard_map'``: ``jax.shard_map`` over the same mesh; the step runs on each device's shard and
  averages gradients and metrics with explicit ``lax.pmean`` (``step.train_step(...,
  axis_name='data')``); BatchNorm syncs its statistics over 'data' (the model is built with
  ``axis_name='data'``).
- ``'pmap'``: ``jax.pmap``; the state is replicated with a leading device axis and the batch
  reshaped to ``[local_devices, per_device, ...]``.

``data.batch_size`` is the GLOBAL batch: per-device batch × devices. Each process feeds its own
``global / process_count`` rows and the engine assembles the global array
(``jax.make_array_from_process_local_data``). ``parallel.grad_accum = k`` splits each device's
share into ``k`` micro-batches run one after another inside the compiled step (``lax.scan``):
gradients are averaged and one optimiser update is applied. Micro-batch ``i`` takes the ``i``-th
slice of every device's share in every mode, so the three modes compute the same numbers.

What differs between the modes (and from one device holding the whole batch), beyond float
summation order: under 'shard_map'/'pmap' the loss is the mean of the per-device losses (equal to
the global mean when every device has the same number of labelled pixels) and OHEM picks hard
pixels within each device's share; under 'jit' both act on the global batch. Dropout streams are
folded with the device index under 'shard_map'/'pmap'. With ``grad_accum > 1`` BatchNorm
normalises each micro-batch with its own statistics and the running averages receive ``k``
momentum updates per step, so results differ from one big batch unless BatchNorm is frozen.

``python -m sfs_jax.benchmarks.parallel --bench`` times the step of a small BiSeNet + DCRM on 1
and 8 (simulated, on CPU) devices in every mode; ``--memory`` prints XLA's memory estimate of a
one-device step per ``grad_accum`` (see docs/SCALING.md).
"""

from __future__ import annotations

import dataclasses
import functools
import os
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from sfs_jax import step as step_lib
from sfs_jax.metrics import confusion_matrix
from sfs_jax.models import fold

AXIS = "data"
MODES = ("jit", "shard_map", "pmap")
BATCH_KEYS = ("image", "label")
PyTree = Any


# -- configuration ---------------------------------------------------------------------------------
def parallel_settings(parallel_config: Any) -> tuple[str, int]:
    """``(mode, grad_accum)`` from ``config.parallel``, validated with errors naming the key."""
    mode = parallel_config.mode
    if mode not in MODES:
        raise ValueError(f"config key 'parallel.mode' must be one of {MODES}, got '{mode}'")
    accum = parallel_config.grad_accum
    if isinstance(accum, bool) or not isinstance(accum, (int, np.integer)) or accum < 1:
        raise ValueError(f"config key 'parallel.grad_accum' must be an int >= 1, got {accum!r}")
    return mode, int(accum)


def batch_norm_axis(parallel_config: Any) -> str | None:
    """The axis BatchNorm syncs its statistics over: none under ``jit`` (XLA sees the global batch),
    ``'data'`` under ``shard_map``/``pmap`` (each device sees only its share)."""
    mode, _ = parallel_settings(parallel_config)
    return None if mode == "jit" else AXIS


def per_device_batch(global_batch: int, num_devices: int, grad_accum: int = 1) -> int:
    """The per-device batch of a global batch, or a ``ValueError`` saying which key to change."""
    if global_batch % num_devices:
        raise ValueError(
            f"the global batch {global_batch} (data.batch_size) must be a multiple of the "
            f"{num_devices} devices: global batch = per-device batch x devices")
    local = global_batch // num_devices
    if local % grad_accum:
        raise ValueError(
            f"parallel.grad_accum={grad_accum} must divide the per-device batch {local} "
            f"(data.batch_size={global_batch} over {num_devices} devices)")
    return local


def make_mesh(devices: Sequence[Any] | None = None) -> Mesh:
    """A one-axis data-parallel mesh over ``devices`` (default: all devices of all processes).

    Built with ``Mesh`` rather than ``jax.make_mesh`` so that its axis type stays 'auto': under
    explicit axes (``make_mesh``'s default since jax 0.10) a plain jitted conv on a sharded batch
    is refused.
    """
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices), (AXIS,))


# -- multi-process start-up ------------------------------------------------------------------------
def _env_int(env: Mapping[str, str], key: str, default: int = 0) -> int:
    value = env.get(key, "")
    if value == "":
        return default
    try:
        return int(value)
    except ValueError:
        raise ValueError(f"environment variable {key}={value!r} is not an integer") from None


def distributed_settings(env: Mapping[str, str] | None = None) -> dict[str, Any] | None:
    """The arguments :func:`initialize_distributed` passes to ``jax.distributed.initialize``, read
    from the environment, or ``None`` for a single-process run.

    - ``SFS_COORDINATOR=host:port`` with ``SFS_NUM_PROCESSES`` and ``SFS_PROCESS_ID`` (and
      optionally ``SFS_LOCAL_DEVICE_IDS=0,1``): explicit, for any launcher;
    - ``SFS_DISTRIBUTED=1``: let JAX detect the cluster; ``SFS_DISTRIBUTED=0``: never initialise;
    - inside an ``srun`` step with more than one task (``SLURM_STEP_NODELIST`` set and
      ``SLURM_STEP_NUM_TASKS`` or ``SLURM_NTASKS`` > 1), under Open MPI
      (``OMPI_COMM_WORLD_SIZE`` > 1) or on a multi-host Cloud TPU (``TPU_WORKER_HOSTNAMES`` lists
      several hosts): JAX's own cluster detection (``{}``).
    """
    env = os.environ if env is None else env
    flag = env.get("SFS_DISTRIBUTED", "")
    if flag == "0":
        return None
    coordinator = env.get("SFS_COORDINATOR", "")
    if coordinator:
        if ":" not in coordinator:
            raise ValueError(f"SFS_COORDINATOR={coordinator!r} must be host:port")
        missing = [k for k in ("SFS_NUM_PROCESSES", "SFS_PROCESS_ID") if env.get(k, "") == ""]
        if missing:
            raise ValueError(f"SFS_COORDINATOR is set but {' and '.join(missing)} is not")
        count, index = _env_int(env, "SFS_NUM_PROCESSES"), _env_int(env, "SFS_PROCESS_ID")
        if count < 1 or not 0 <= index < count:
            raise ValueError(f"SFS_PROCESS_ID={index} must lie in [0, SFS_NUM_PROCESSES={count})")
        settings: dict[str, Any] = dict(coordinator_address=coordinator, num_processes=count,
                                        process_id=index)
        ids = env.get("SFS_LOCAL_DEVICE_IDS", "")
        if ids:
            try:
                settings["local_device_ids"] = [int(i) for i in ids.split(",")]
            except ValueError:
                raise ValueError(f"SFS_LOCAL_DEVICE_IDS={ids!r} must be like '0,1'") from None
        return settings
    if flag == "1":
        return {}
    slurm_tasks = _env_int(env, "SLURM_STEP_NUM_TASKS", _env_int(env, "SLURM_NTASKS", 1))
    if "SLURM_STEP_NODELIST" in env and slurm_tasks > 1:
        return {}
    if _env_int(env, "OMPI_COMM_WORLD_SIZE", 1) > 1:
        return {}
    if "," in env.get("TPU_WORKER_HOSTNAMES", ""):
        return {}
    return None


def initialize_distributed(env: Mapping[str, str] | None = None) -> bool:
    """Join a multi-process job when launched as one (see :func:`distributed_settings`); returns
    whether ``jax.distributed.initialize`` was called. Must run before anything touches a device.

    CPU processes exchange collectives through gloo (``jax_cpu_collectives_implementation``); the
    setting only affects the CPU backend, so it is harmless on GPU and TPU hosts.
    """
    settings = distributed_settings(env)
    if settings is None or jax.distributed.is_initialized():
        return False
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(**settings)
    return True


# -- data layout -----------------------------------------------------------------------------------
def _is_multiprocess() -> bool:
    return jax.process_count() > 1


def _to_sharding(x: Any, sharding: NamedSharding) -> jax.Array:
    """A global array laid out as ``sharding`` from a value every process holds in full (host data,
    a local array, or an array already on the mesh)."""
    if isinstance(x, jax.Array) and x.sharding == sharding:
        return x
    # An 'equivalent' layout is not enough: jit caches on the sharding itself, so a state left on a
    # SingleDeviceSharding would make the second step (fed the step's NamedSharding output)
    # compile the whole train step again.
    if not _is_multiprocess():
        return jax.device_put(x, sharding)
    host = np.asarray(x)  # fully addressable, or fully replicated over processes
    return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])


def _replicate_key(rng: jax.Array, sharding: NamedSharding) -> jax.Array:
    """A PRNG key every process can pass to a computation over all devices."""
    if not _is_multiprocess():
        return rng
    if jax.dtypes.issubdtype(rng.dtype, jax.dtypes.prng_key):
        data = _to_sharding(np.asarray(jax.random.key_data(rng)), sharding)
        return jax.random.wrap_key_data(data, impl=jax.random.key_impl(rng))
    return _to_sharding(rng, sharding)


def _pad_rows(x: np.ndarray, rows: int, value: int) -> np.ndarray:
    if rows == len(x):
        return x
    pad = np.full((rows - len(x), *x.shape[1:]), value, x.dtype)
    return np.concatenate([x, pad])


def _interleave_micro(x: jax.Array, num_devices: int, grad_accum: int) -> jax.Array:
    """Reorder a global batch (device-major, contiguous per-device shards) so that its ``k``
    contiguous slices are the micro-batches ``shard_map``/``pmap`` see: slice ``i`` holds the
    ``i``-th part of every device's shard. Each slice then stays spread over all devices."""
    if grad_accum == 1:
        return x
    rest = x.shape[1:]
    y = x.reshape(num_devices, grad_accum, -1, *rest).swapaxes(0, 1)
    return y.reshape(x.shape)


def _gathered_predictions(logits: jax.Array, valid: jax.Array | None,
                          axis_name: str | None) -> jax.Array:
    """Argmax predictions of the whole (global) batch, real rows first (padding rows last)."""
    pred = jnp.argmax(logits, axis=-1).astype(jnp.int32)
    if axis_name is not None:
        pred = jax.lax.all_gather(pred, axis_name, tiled=True)
        valid = None if valid is None else jax.lax.all_gather(valid, axis_name, tiled=True)
    if valid is not None:
        pred = pred[jnp.argsort(~valid, stable=True)]
    return pred


# -- the engine ------------------------------------------------------------------------------------
@dataclasses.dataclass
class Engine:
    """Compiled train/eval steps bound to a mesh, and the layout of state and batches for them.

    ``train_step(state, batch, rng) -> (state, metrics)`` takes and returns the engine's layout
    (``put_state``/``put_batch``); metrics are scalars. ``eval_step(state, batch) ->
    (confusion [C, C] int32, predictions [global batch, H, W] int32)``, both whole on every process.
    """

    mesh: Mesh
    train_step: Callable[..., Any]
    eval_step: Callable[..., Any]
    mode: str = "jit"
    grad_accum: int = 1

    @property
    def num_devices(self) -> int:
        return self.mesh.size

    @property
    def local_devices(self) -> list[Any]:
        """This process's devices in mesh order (they hold its rows of the global batch)."""
        mine = jax.process_index()
        return [d for d in self.mesh.devices.flat if d.process_index == mine]

    @property
    def replicated(self) -> NamedSharding:
        return NamedSharding(self.mesh, P())

    def _local_mesh(self) -> Mesh:
        return Mesh(np.asarray(self.local_devices), (AXIS,))

    def put_state(self, state: PyTree) -> PyTree:
        """The engine's layout of a single-copy state (host arrays, arrays on any devices, or the
        output of ``get_state``): replicated on the mesh, or under 'pmap' stacked over the local
        devices. The result may share buffers with ``state``, and ``train_step`` donates its
        input: do not use ``state`` afterwards (pass host copies to place one state twice)."""
        state = jax.tree_util.tree_map(lambda x: _to_sharding(x, self.replicated), state)
        if self.mode != "pmap":
            return state
        local = NamedSharding(self._local_mesh(), P(AXIS))

        def stack(x: jax.Array) -> jax.Array:
            pieces = {s.device: s.data for s in x.addressable_shards}
            rows = [pieces[d][None] for d in self.local_devices]
            return jax.make_array_from_single_device_arrays((len(rows), *x.shape), local, rows)

        return jax.tree_util.tree_map(stack, state)

    def get_state(self, state: PyTree) -> PyTree:
        """One copy of the state, replicated on the mesh, in buffers of its own (safe to keep
        while ``state`` is donated to the next step): for checkpoints, or to ``put_state`` onto
        another engine, whatever its device count."""
        if self.mode != "pmap":
            return jax.jit(lambda s: jax.tree_util.tree_map(jnp.copy, s),
                           out_shardings=self.replicated)(state)

        def first(x: jax.Array) -> jax.Array:
            rows = [s.data.reshape(s.data.shape[1:]) for s in x.addressable_shards]
            return jax.make_array_from_single_device_arrays(x.shape[1:], self.replicated, rows)

        return jax.tree_util.tree_map(first, state)

    def put_batch(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        """This process's rows of a batch (``{'image', 'label'}``; other keys are dropped) on the
        devices: the global batch sharded over 'data' (under 'pmap': ``[local_devices, b, ...]``).

        A batch that does not divide by the local devices is padded (black images, ignored labels)
        and marked, so that ``eval_step`` can evaluate any batch size (padding counts nowhere);
        ``train_step`` refuses a padded batch with an error naming ``data.batch_size``.
        """
        missing = [k for k in BATCH_KEYS if k not in batch]
        if missing:
            raise KeyError(f"batch lacks {missing} (has {sorted(batch)})")
        host = {k: np.asarray(batch[k]) for k in BATCH_KEYS}
        n = len(host["image"])
        if len(host["label"]) != n:
            raise ValueError(f"batch has {n} images but {len(host['label'])} labels")
        local = len(self.local_devices)
        rows = -(-n // local) * local
        out: dict[str, Any] = {}
        if rows != n:
            valid = _pad_rows(np.ones(n, bool), rows, False)
            host = {"image": _pad_rows(host["image"], rows, 0),
                    "label": _pad_rows(host["label"], rows, 255), "valid": valid}
            out["num_real"] = n * jax.process_count()  # every process feeds the same batch size
        if self.mode == "pmap":
            sharding = NamedSharding(self._local_mesh(), P(AXIS))
            for k, v in host.items():
                out[k] = jax.device_put(v.reshape(local, rows // local, *v.shape[1:]), sharding)
        else:
            sharding = NamedSharding(self.mesh, P(AXIS))
            for k, v in host.items():
                out[k] = jax.make_array_from_process_local_data(sharding, v)
        return out


def _check_model_axis(model: Any, mode: str) -> None:
    want = None if mode == "jit" else AXIS
    have = getattr(model, "axis_name", None)
    if have != want:
        raise ValueError(
            f"parallel.mode='{mode}' needs a model built with axis_name={want!r} (got {have!r}); "
            "pass axis_name=parallel.batch_norm_axis(config.parallel) to models.create")


def _compile(mode: str, mesh: Mesh, step_kw: dict[str, Any], local_train: Callable,
             local_eval: Callable) -> tuple[Callable, Callable]:
    """The train and eval steps of ``mode``: ``local_*`` are the per-device bodies."""
    n = mesh.size
    replicated = NamedSharding(mesh, P())
    accum = step_kw["grad_accum"]
    if mode == "jit":
        def global_train(state, batch, rng):
            batch = {k: _interleave_micro(v, n, accum) for k, v in batch.items()}
            return step_lib.train_step(state, batch, rng, **step_kw)

        train = jax.jit(global_train, donate_argnums=(0,), out_shardings=replicated)
        evaluate = jax.jit(functools.partial(local_eval, axis_name=None),
                           out_shardings=replicated)
    elif mode == "shard_map":
        # check_vma=False: the replicated (P()) state is then a device-local value inside the map,
        # so parameter gradients are per-device and the step's pmean gives their mean. (Under the
        # default check_vma=True the transpose rule would already have summed them over 'data'.)
        train = jax.jit(jax.shard_map(local_train, mesh=mesh, in_specs=(P(), P(AXIS), P()),
                                      out_specs=P(), check_vma=False), donate_argnums=(0,))
        evaluate = jax.jit(jax.shard_map(functools.partial(local_eval, axis_name=AXIS),
                                         mesh=mesh, in_specs=(P(), P(AXIS)), out_specs=P(),
                                         check_vma=False))
    else:
        devices = None if n == jax.device_count() else list(mesh.devices.flat)
        pmapped = jax.pmap(local_train, AXIS, in_axes=(0, 0, None), donate_argnums=(0,),
                           devices=devices)
        pmapped_eval = jax.pmap(functools.partial(local_eval, axis_name=AXIS), AXIS,
                                devices=devices)
        first = lambda tree: jax.tree_util.tree_map(lambda x: x[0], tree)  # replicas agree

        def train(state, batch, rng):
            state, metrics = pmapped(state, batch, rng)
            return state, first(metrics)

        def evaluate(state, batch):
            return first(pmapped_eval(state, batch))
    return train, evaluate


def create_engine(parallel_config: Any, *, model: Any, tx: Any, train_config: Any,
                  num_classes: int, mesh: Mesh | None = None,
                  fold_batch_norm: bool = False) -> Engine:
    """Compile ``step.train_step`` and an evaluation step for ``parallel.mode`` on ``mesh``
    (default: every device of every process); ``model`` must be built with
    ``axis_name=batch_norm_axis(parallel_config)``. Compilation happens at the first call.
    ``fold_batch_norm`` (``eval.fold_batch_norm``) folds BatchNorms into their convolutions in
    the evaluation step only (:mod:`sfs_jax.models.fold`)."""
    mode, accum = parallel_settings(parallel_config)
    _check_model_axis(model, mode)
    mesh = make_mesh() if mesh is None else mesh
    n = mesh.size
    replicated = NamedSharding(mesh, P())
    step_kw = dict(model=model, tx=tx, train_config=train_config, grad_accum=accum)

    def local_train(state, batch, rng):
        rng = jax.random.fold_in(rng, jax.lax.axis_index(AXIS))
        return step_lib.train_step(state, batch, rng, axis_name=AXIS, **step_kw)

    forward = fold.eval_apply(model, fold_batch_norm)

    def local_eval(state, batch, axis_name):
        logits = forward(state.variables, batch["image"])
        cm = confusion_matrix(jnp.argmax(logits, axis=-1), batch["label"], num_classes)
        if axis_name is not None:
            cm = jax.lax.psum(cm, axis_name)
        return cm, _gathered_predictions(logits, batch.get("valid"), axis_name)

    train, evaluate = _compile(mode, mesh, step_kw, local_train, local_eval)

    def train_step(state: PyTree, batch: Mapping[str, Any], rng: jax.Array
                   ) -> tuple[PyTree, dict[str, jax.Array]]:
        if "num_real" in batch:  # put_batch padded it: the global batch does not divide
            per_device_batch(int(batch["num_real"]), n, accum)
        image = batch["image"]
        rows = image.shape[0] * (image.shape[1] * jax.process_count() if mode == "pmap" else 1)
        per_device_batch(rows, n, accum)
        inputs = {k: batch[k] for k in BATCH_KEYS}
        return train(state, inputs, _replicate_key(rng, replicated))

    def eval_step(state: PyTree, batch: Mapping[str, Any]) -> tuple[jax.Array, jax.Array]:
        inputs = {k: v for k, v in batch.items() if k != "num_real"}
        cm, pred = evaluate(state, inputs)
        if "num_real" in batch:
            pred = pred[: int(batch["num_real"])]
        return cm, pred

    return Engine(mesh=mesh, train_step=train_step, eval_step=eval_step, mode=mode,
                  grad_accum=accum)
