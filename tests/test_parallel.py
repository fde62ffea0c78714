"""Mesh construction, logical-axis sharding rules and host->global batches on 8 fake CPU devices."""

import json

import pytest

from ecot_jax.config import ConfigError, MeshConfig
from ecot_jax.parallel import resolve_mesh_shape
from conftest import run_py


def test_resolve_mesh_shape():
    assert resolve_mesh_shape(MeshConfig(data=-1, fsdp=1), 8) == (8, 1, 1)
    assert resolve_mesh_shape(MeshConfig(data=4, fsdp=-1), 8) == (4, 2, 1)
    assert resolve_mesh_shape(MeshConfig(data=1, fsdp=8), 8) == (1, 8, 1)
    with pytest.raises(ConfigError, match="do not divide"):
        resolve_mesh_shape(MeshConfig(data=3, fsdp=-1), 8)
    with pytest.raises(ConfigError, match="product 8"):
        resolve_mesh_shape(MeshConfig(data=2, fsdp=2), 8)
    with pytest.raises(ConfigError, match="at most one"):
        resolve_mesh_shape(MeshConfig(data=-1, fsdp=-1), 8)


CODE = r'''
import json, jax, jax.numpy as jnp, numpy as np, flax.linen as nn
from ecot_jax.parallel import make_mesh, param_shardings, host_local_to_global
from ecot_jax.config import MeshConfig

class M(nn.Module):
    @nn.compact
    def __call__(self, x):
        w = self.param("w", nn.with_logical_partitioning(nn.initializers.normal(), ("embed", "mlp")), (64, 256))
        odd = self.param("odd", nn.with_logical_partitioning(nn.initializers.normal(), ("embed", "mlp")), (63, 5))
        small = self.param("small", nn.with_logical_partitioning(nn.initializers.zeros, ("mlp",)), (8,))
        return x @ w

abstract = jax.eval_shape(M().init, jax.random.PRNGKey(0), jnp.zeros((2, 64)))
out = {}
for d, f in [(8, 1), (4, 2), (1, 8)]:
    cfg = MeshConfig(data=d, fsdp=f, tensor=1, shard_threshold=64)
    mesh = make_mesh(cfg)
    sh = param_shardings(abstract, mesh, cfg)["params"]
    params = jax.jit(lambda k: nn.meta.unbox(M().init(k, jnp.zeros((2, 64)))), out_shardings={"params": sh})(jax.random.PRNGKey(0))
    w = params["params"]["w"]
    batch = host_local_to_global({"x": np.arange(16 * 3).reshape(16, 3)}, mesh)["x"]
    out[f"{d}x{f}"] = {
        "w_spec": str(sh["w"].spec), "w_shard_shape": list(w.addressable_shards[0].data.shape),
        "odd_spec": str(sh["odd"].spec), "small_spec": str(sh["small"].spec),
        "batch_shard_shape": list(batch.addressable_shards[0].data.shape),
        "batch_devices": len(batch.sharding.device_set),
        "batch_ok": bool(np.array_equal(np.asarray(batch), np.arange(48).reshape(16, 3))),
    }
print("RESULT" + json.dumps(out))
'''


def test_sharding_on_8_fake_devices():
    r = run_py(CODE, devices=8, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(r.stdout.split("RESULT")[1])
    # 8x1: no fsdp -> weights replicated; batch split 8 ways.
    assert res["8x1"]["w_shard_shape"] == [64, 256]
    assert res["8x1"]["batch_shard_shape"] == [2, 3]
    # 4x2: embed dim split over fsdp=2; batch split over data*fsdp = 8.
    assert res["4x2"]["w_shard_shape"] == [32, 256]
    assert res["4x2"]["batch_shard_shape"] == [2, 3]
    # 1x8: embed split 8 ways.
    assert res["1x8"]["w_shard_shape"] == [8, 256]
    for k in res:
        assert res[k]["batch_devices"] == 8 and res[k]["batch_ok"]
        assert res[k]["small_spec"] in ("P()", "PartitionSpec()")  # below threshold -> replicated
    # 63 rows don't divide by fsdp 2 or 8 -> that dim falls back to replication.
    assert "fsdp" not in res["4x2"]["odd_spec"] and "fsdp" not in res["1x8"]["odd_spec"]


def test_bad_multi_process_settings_are_named(monkeypatch):
    from ecot_jax.config import ConfigError
    from ecot_jax.parallel import maybe_initialize_distributed

    for kw, needle in ((dict(num_processes=0), "--num-processes 0 must be >= 1"),
                       (dict(coordinator="h:1", num_processes=2, process_id=5), "--process-id 5 must lie in 0..1"),
                       (dict(coordinator="h:1", num_processes=2, process_id=-1), "--process-id -1"),
                       (dict(coordinator="nohostport", num_processes=2, process_id=0), "must be HOST:PORT")):
        with pytest.raises(ConfigError, match=needle):
            maybe_initialize_distributed(**kw)
    monkeypatch.setenv("ECOT_NUM_PROCESSES", "abc")
    with pytest.raises(ConfigError, match="ECOT_NUM_PROCESSES='abc' must be an integer"):
        maybe_initialize_distributed()
