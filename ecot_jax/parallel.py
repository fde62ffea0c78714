"""Device mesh, logical-axis sharding rules, multi-host start-up, and host -> global arrays.

The one place that knows how arrays are laid out over devices:

- `make_mesh(mesh_cfg)`: a `Mesh` with axes ("data", "fsdp", "tensor"); sizes may be -1 (auto).
- `LOGICAL_RULES`: logical axis names used by the model (batch, embed, heads, mlp, vocab, ...)
  mapped to mesh axes. Models only ever name logical axes.
- `param_shardings(abstract_tree, mesh, mesh_cfg)`: `NamedSharding`s for a (boxed) abstract
  parameter tree from `jax.eval_shape`: arrays below `shard_threshold` elements are replicated,
  and a dimension whose size the mesh axis does not divide falls back to replication (logged).
- `host_local_to_global(batch, mesh)`: process-local numpy batches -> global `jax.Array`s
  sharded over ("data", "fsdp") along the leading axis.
- `maybe_initialize_distributed(...)`: `jax.distributed.initialize` from flags or the usual
  cluster environment variables (SLURM, OpenMPI, TPU pods are detected by JAX itself), within
  `init_timeout` seconds (--init-timeout) or a one-line error.
- `device_name()`: the string that results and benchmarks record as the device they ran on.
"""

from __future__ import annotations

import errno
import hashlib
import logging
import math
import os
import socket
import sys
import threading
import time
from typing import Any, Optional, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from ecot_jax.config import MESH_AXES, Config, MeshConfig, check_mesh_sizes
from ecot_jax.errors import ConfigError, UserError

log = logging.getLogger(__name__)

BATCH_AXES = ("data", "fsdp")

# logical axis -> mesh axis (or a tuple of mesh axes, or None = replicated).
LOGICAL_RULES: tuple[tuple[str, Any], ...] = (
    ("batch", BATCH_AXES),
    ("embed", "fsdp"),
    ("vit_embed", "fsdp"),
    ("mlp", "tensor"),
    ("heads", "tensor"),
    ("kv_heads", "tensor"),
    ("q_heads", "tensor"),
    ("vocab", "tensor"),
    ("patches", None),
    ("length", None),
    ("kv_length", None),
    ("head_dim", None),
    ("layers", None),
    ("norm", None),
)


def resolve_mesh_shape(mesh_cfg: MeshConfig, num_devices: int) -> tuple[int, int, int]:
    """Sizes of (data, fsdp, tensor) for `num_devices`; at most one size may be -1."""
    check_mesh_sizes(mesh_cfg)
    sizes = [mesh_cfg.data, mesh_cfg.fsdp, mesh_cfg.tensor]
    autos = [i for i, s in enumerate(sizes) if s == -1]
    fixed = math.prod(s for s in sizes if s != -1)
    if autos:
        if num_devices % fixed:
            raise ConfigError(
                f"train.mesh: fixed sizes {dict(zip(MESH_AXES, sizes))} (product {fixed}) do not divide "
                f"the {num_devices} devices; choose sizes whose product divides {num_devices}")
        sizes[autos[0]] = num_devices // fixed
    elif fixed != num_devices:
        raise ConfigError(
            f"train.mesh: data*fsdp*tensor = {fixed} but there are {num_devices} devices; "
            f"set one size to -1 or make the product {num_devices}")
    return tuple(sizes)  # type: ignore[return-value]


def make_mesh(mesh_cfg: MeshConfig, devices: Optional[Sequence[jax.Device]] = None) -> Mesh:
    """A 3-D mesh ("data", "fsdp", "tensor") over all (or the given) devices."""
    devices = list(devices) if devices is not None else jax.devices()
    shape = resolve_mesh_shape(mesh_cfg, len(devices))
    try:
        from jax.experimental import mesh_utils

        arr = mesh_utils.create_device_mesh(shape, devices=devices, allow_split_physical_axes=True)
    except Exception:  # CPU fake devices or unusual topologies
        arr = np.asarray(devices).reshape(shape)
    return Mesh(arr, MESH_AXES)


def logical_to_spec(names: Sequence[Optional[str]], rules=LOGICAL_RULES) -> P:
    table = dict(rules)
    out = []
    used: set[str] = set()
    for n in names:
        axes = table.get(n) if n is not None else None
        if axes is None:
            out.append(None)
            continue
        axes_t = (axes,) if isinstance(axes, str) else tuple(axes)
        axes_t = tuple(a for a in axes_t if a not in used)
        used.update(axes_t)
        out.append(axes_t if len(axes_t) > 1 else (axes_t[0] if axes_t else None))
    return P(*out)


def _axis_size(mesh: Mesh, axes) -> int:
    if axes is None:
        return 1
    axes_t = (axes,) if isinstance(axes, str) else tuple(axes)
    return math.prod(mesh.shape[a] for a in axes_t)


def _fit_spec(shape: Sequence[int], spec: P, mesh: Mesh, path: str, threshold: int) -> P:
    """Drop mesh axes that don't divide their dimension; replicate small arrays."""
    if math.prod(shape) < threshold:
        return P()
    parts = list(spec) + [None] * (len(shape) - len(spec))
    fixed = []
    for dim, axes in zip(shape, parts):
        if axes is not None and dim % _axis_size(mesh, axes):
            log.info("sharding: %s dim %d (size %d) not divisible by mesh axes %s -> replicated on that dim",
                     path, len(fixed), dim, axes)
            axes = None
        fixed.append(axes)
    return P(*fixed)


def _unbox(tree):
    """Split a flax boxed tree into (plain tree, logical names tree)."""

    def names_of(x):
        if isinstance(x, nn.Partitioned):
            return tuple(x.names)
        if isinstance(x, nn.LogicallyPartitioned):
            return tuple(x.names)
        return None

    is_leaf = lambda x: isinstance(x, (nn.Partitioned, nn.LogicallyPartitioned))
    names = jax.tree_util.tree_map(names_of, tree, is_leaf=is_leaf)
    plain = nn.meta.unbox(tree)
    return plain, names


def param_specs(abstract_tree, mesh: Mesh, mesh_cfg: Optional[MeshConfig] = None, rules=LOGICAL_RULES):
    """PartitionSpecs for a (possibly boxed) abstract tree; unboxed leaves are replicated."""
    threshold = (mesh_cfg or MeshConfig()).shard_threshold
    plain, names = _unbox(abstract_tree)
    flat, treedef = jax.tree_util.tree_flatten_with_path(plain)
    names_flat = treedef.flatten_up_to(names) if names is not None else [None] * len(flat)
    specs = []
    for (path, leaf), nm in zip(flat, names_flat):
        shape = getattr(leaf, "shape", ())
        pstr = jax.tree_util.keystr(path)
        spec = logical_to_spec(nm, rules) if nm else P()
        specs.append(_fit_spec(shape, spec, mesh, pstr, threshold) if shape else P())
    return jax.tree_util.tree_unflatten(treedef, specs)


def param_shardings(abstract_tree, mesh: Mesh, mesh_cfg: Optional[MeshConfig] = None, rules=LOGICAL_RULES):
    """NamedShardings matching the *unboxed* structure of `abstract_tree`."""
    specs = param_specs(abstract_tree, mesh, mesh_cfg, rules)
    return jax.tree_util.tree_map(lambda s: NamedSharding(mesh, s), specs,
                                  is_leaf=lambda x: isinstance(x, P))


def fsdp_specs(abstract_tree, mesh: Mesh, mesh_cfg: Optional[MeshConfig] = None):
    """Alternative tactic (openpi style): shard each array's largest dim divisible by fsdp size."""
    threshold = (mesh_cfg or MeshConfig()).shard_threshold
    n = mesh.shape["fsdp"]
    plain, _ = _unbox(abstract_tree)

    def one(leaf):
        shape = getattr(leaf, "shape", ())
        if n == 1 or not shape or math.prod(shape) < threshold:
            return P()
        for i in np.argsort(shape)[::-1]:
            if shape[i] % n == 0:
                parts = [None] * len(shape)
                parts[i] = "fsdp"
                return P(*parts)
        return P()

    return jax.tree_util.tree_map(one, plain)


def batch_sharding(mesh: Mesh, ndim: int = 1) -> NamedSharding:
    return NamedSharding(mesh, P(BATCH_AXES, *([None] * (ndim - 1))))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def batch_divisor(mesh: Mesh) -> int:
    return _axis_size(mesh, BATCH_AXES)


def host_local_to_global(batch: dict, mesh: Mesh) -> dict:
    """Turn this process's slice of the batch (numpy, leading axis = local batch) into global arrays.

    Every process passes its own local slice; the global batch is the concatenation in process
    order. With one process this is a plain sharded device_put.
    """
    out = {}
    for k, v in batch.items():
        v = np.asarray(v)
        sharding = batch_sharding(mesh, v.ndim)
        if jax.process_count() == 1:
            if v.shape[0] % batch_divisor(mesh):
                raise ConfigError(f"batch size {v.shape[0]} is not divisible by the data*fsdp mesh size "
                                  f"{batch_divisor(mesh)}; choose train.batch_size as a multiple of it")
            out[k] = jax.device_put(v, sharding)
        else:
            out[k] = jax.make_array_from_process_local_data(sharding, v)
    return out


def process_index() -> int:
    return jax.process_index()


def process_count() -> int:
    return jax.process_count()


_CLUSTER_ENV = ("SLURM_JOB_ID", "OMPI_COMM_WORLD_SIZE", "TPU_WORKER_HOSTNAMES", "MEGASCALE_COORDINATOR_ADDRESS")

DEFAULT_INIT_TIMEOUT = 120.0  # seconds every process waits for the others at a multi-process start
_JAX_TIMEOUT_GRACE = 10  # jax's own deadline lies this much later: the watchdog's message comes first


def parse_coordinator(address: str) -> tuple[str, int]:
    """--coordinator HOST:PORT (an IPv6 host in brackets, [::1]:23456) -> (host, port); a
    ConfigError naming what is wrong with it."""
    host, sep, port = address.rpartition(":")
    if not sep or not host:
        raise ConfigError(f"--coordinator {address!r} must be HOST:PORT, e.g. 10.0.0.1:23456")
    if not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ConfigError(f"--coordinator {address!r}: the port {port!r} must be a number in 1..65535 "
                          f"(HOST:PORT, e.g. 10.0.0.1:23456)")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    elif ":" in host:
        raise ConfigError(f"--coordinator {address!r}: write an IPv6 host in brackets, e.g. [{host}]:{port}")
    return host, int(port)


def wait_for_coordinator(address: str, timeout: float, process_id: int, num_processes: int) -> None:
    """A process other than 0: retry a plain TCP connection to the coordinator `address` until it
    accepts or `timeout` seconds pass, then a one-line UserError (jax.distributed would wait its
    own timeout and abort the process with a C++ stack trace)."""
    host, port = parse_coordinator(address)
    deadline = time.monotonic() + timeout
    last = "no answer"
    while True:
        left = deadline - time.monotonic()
        try:
            with socket.create_connection((host, port), timeout=max(0.1, min(2.0, left))):
                return
        except socket.gaierror as e:
            raise UserError(f"--coordinator {address}: cannot resolve the host {host!r} ({e.strerror or e}); "
                            f"check the address") from None
        except OSError as e:
            last = (e.strerror or type(e).__name__).lower()
        left = deadline - time.monotonic()
        if left <= 0:
            break
        time.sleep(min(0.5, left))
    raise UserError(f"cannot reach the coordinator {address} within {timeout:g} s (process {process_id} of "
                    f"{num_processes}; last try: {last}): start process 0 first, check the address, or raise "
                    f"--init-timeout")


def check_coordinator_port(address: str) -> None:
    """Process 0 runs the coordinator on the port of `address`: a one-line UserError when it is
    taken (jax.distributed would abort the process) or needs privileges."""
    _, port = parse_coordinator(address)
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("", port))
        except OSError as e:
            if e.errno == errno.EADDRINUSE:
                raise UserError(f"--coordinator {address}: port {port} is in use on this machine, where process 0 "
                                f"runs the coordinator: choose a free port for every process, or stop the "
                                f"process that holds it") from None
            if e.errno == errno.EACCES:
                raise UserError(f"--coordinator {address}: port {port} needs privileges to listen on; choose a "
                                f"port above 1023") from None
            log.debug("coordinator port %d: bind check inconclusive (%s)", port, e)


def _start_watchdog(seconds: float, message: str) -> threading.Timer:
    """After `seconds`, print `message` as the CLI prints a user error and exit with code 2: a
    jax.distributed start that times out terminates the process from C++ (no Python exception),
    after a stack trace; this ends it first, with one line. Cancel it once the start returned."""

    def fire():
        logging.shutdown()
        sys.stderr.write(f"error: {message}\n")
        sys.stderr.flush()
        os._exit(2)

    t = threading.Timer(seconds, fire)
    t.daemon = True
    t.start()
    return t


def maybe_initialize_distributed(coordinator: Optional[str] = None, num_processes: Optional[int] = None,
                                 process_id: Optional[int] = None, local_device_ids: Optional[str] = None,
                                 init_timeout: float = DEFAULT_INIT_TIMEOUT) -> bool:
    """Call `jax.distributed.initialize` when flags or cluster variables ask for several processes.

    Flags win over the environment; the variables ECOT_COORDINATOR, ECOT_NUM_PROCESSES and
    ECOT_PROCESS_ID (set by tools/launch_local.py) come next; SLURM / Open MPI / TPU pod
    variables are left to JAX's own cluster detection. Returns True when initialised.

    Every process waits at most `init_timeout` seconds (--init-timeout) for the others: a
    process other than 0 first checks that the coordinator's HOST:PORT accepts connections
    (`wait_for_coordinator`), process 0 that its port is free; a start that still does not
    complete in time ends the process with a one-line error and exit code 2. Bad settings (an
    address without a valid port, a process id outside 0..N-1, one of the three missing) are
    ConfigErrors.
    """
    env = os.environ
    coordinator = coordinator or env.get("ECOT_COORDINATOR") or env.get("JAX_COORDINATOR_ADDRESS")

    def env_int(name):
        try:
            return int(env[name])
        except ValueError:
            raise ConfigError(f"{name}={env[name]!r} must be an integer") from None

    if num_processes is None and env.get("ECOT_NUM_PROCESSES"):
        num_processes = env_int("ECOT_NUM_PROCESSES")
    if process_id is None and env.get("ECOT_PROCESS_ID"):
        process_id = env_int("ECOT_PROCESS_ID")
    if not (isinstance(init_timeout, (int, float)) and math.isfinite(init_timeout) and init_timeout > 0):
        raise ConfigError(f"--init-timeout {init_timeout} must be a positive number of seconds")
    if num_processes is not None and num_processes < 1:
        raise ConfigError(f"--num-processes {num_processes} must be >= 1")
    if process_id is not None and num_processes is None:
        raise ConfigError(f"--process-id {process_id} needs --num-processes N (the number of processes; with "
                          f"--coordinator HOST:PORT)")
    if process_id is not None and not 0 <= process_id < num_processes:
        raise ConfigError(f"--process-id {process_id} must lie in 0..{num_processes - 1} "
                          f"(--num-processes {num_processes})")
    if coordinator is not None:
        parse_coordinator(coordinator)
    explicit = coordinator is not None or (num_processes or 1) > 1
    cluster = any(k in env for k in _CLUSTER_ENV) and env.get("ECOT_NO_DISTRIBUTED") != "1"
    if not explicit and not cluster:
        return False
    if jax.distributed.is_initialized():
        return True
    kwargs: dict[str, Any] = {}
    if coordinator is not None:
        kwargs["coordinator_address"] = coordinator
    if num_processes is not None:
        kwargs["num_processes"] = num_processes
    if process_id is not None:
        kwargs["process_id"] = process_id
    if local_device_ids:
        kwargs["local_device_ids"] = [int(x) for x in local_device_ids.split(",")]
    if explicit and (num_processes is None or process_id is None or coordinator is None):
        raise ConfigError("multi-process run needs --coordinator, --num-processes and --process-id "
                          "(or ECOT_COORDINATOR / ECOT_NUM_PROCESSES / ECOT_PROCESS_ID); got "
                          f"coordinator={coordinator}, num_processes={num_processes}, process_id={process_id}")
    t0 = time.monotonic()
    if explicit:
        if process_id == 0:
            check_coordinator_port(coordinator)
            late = (f"the other processes did not all connect to the coordinator {coordinator} within "
                    f"{init_timeout:g} s (process 0 of {num_processes}): start processes 1..{num_processes - 1} with "
                    f"--coordinator {coordinator} --num-processes {num_processes}, or raise --init-timeout")
        else:
            log.info("process %d of %d: waiting up to %g s for the coordinator %s", process_id, num_processes,
                     init_timeout, coordinator)
            wait_for_coordinator(coordinator, init_timeout, process_id, num_processes)
            late = (f"the processes did not all connect to the coordinator {coordinator} within {init_timeout:g} s "
                    f"(process {process_id} of {num_processes}): start every process 0..{num_processes - 1} with the "
                    f"same --coordinator and --num-processes, or raise --init-timeout")
    else:
        late = (f"jax.distributed did not start within {init_timeout:g} s (the cluster's variables: "
                f"{', '.join(k for k in _CLUSTER_ENV if k in env)}): check that every process of the job started, "
                f"or raise --init-timeout")
    if (env.get("JAX_PLATFORMS") or "").startswith("cpu") or env.get("ECOT_CPU_COLLECTIVES") == "1":
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    left = max(1.0, init_timeout - (time.monotonic() - t0))
    watchdog = _start_watchdog(left, late)
    try:
        jax.distributed.initialize(**kwargs, initialization_timeout=int(math.ceil(left)) + _JAX_TIMEOUT_GRACE)
    except jax.errors.JaxRuntimeError as e:
        raise UserError(f"jax.distributed could not start ({' '.join(str(e).split())[:300]}); check --coordinator, "
                        f"--num-processes and --process-id of every process") from None
    finally:
        watchdog.cancel()
    log.info("jax.distributed: process %d of %d, %d local / %d global devices", jax.process_index(),
             jax.process_count(), jax.local_device_count(), jax.device_count())
    return True


def describe_mesh(mesh: Mesh) -> str:
    return " x ".join(f"{a}={mesh.shape[a]}" for a in mesh.axis_names) + f" ({mesh.devices.size} devices)"


def device_name() -> str:
    """The device a measurement ran on, e.g. 'gpu:NVIDIA H100 80GB HBM3': results.json and the
    benchmarks' JSON record it, since their timings depend on it."""
    d = jax.devices()[0]
    return f"{d.platform}:{d.device_kind}"


# -- multi-process helpers (no-ops in a single process) ---------------------------------------


def barrier(name: str) -> None:
    """Every process waits here until all have arrived."""
    if jax.process_count() > 1:
        multihost_utils.sync_global_devices(name)


def all_processes_agree(ok: bool) -> bool:
    """True when `ok` holds on every process (one process: `ok` itself), so that the processes
    take the same branch (e.g. which checkpoint step to restore) instead of hanging apart."""
    if jax.process_count() == 1:
        return bool(ok)
    flags = np.asarray(multihost_utils.process_allgather(jnp.asarray(int(bool(ok)), jnp.int32)))
    return bool(flags.all())


def bucket_sync(local_len: int) -> int:
    """Multi-process: every process pads its slice of the batch to the longest length of any."""

    return int(np.max(np.asarray(multihost_utils.process_allgather(jnp.asarray(local_len, jnp.int32)))))


def check_same_config_everywhere(cfg: Config) -> None:
    """Processes that disagree on the config stop with a clear error instead of hanging."""
    if jax.process_count() == 1:
        return

    digest = np.frombuffer(hashlib.sha256(cfg.to_yaml().encode()).digest()[:8], np.uint32).astype(np.int64)
    allv = np.asarray(multihost_utils.process_allgather(jnp.asarray(digest)))
    if not (allv == allv[0]).all():
        bad = [i for i in range(len(allv)) if not (allv[i] == allv[0]).all()]
        raise UserError(f"process(es) {bad} have a different config from process 0 "
                        f"(check --config/--set on every process)")
