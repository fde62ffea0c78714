"""The VLA forward pass and the decoder sharded over 8 fake CPU devices equal one device."""

from conftest import run_py

CODE = r"""
import jax, jax.numpy as jnp, numpy as np, flax.linen as nn
from jax.sharding import NamedSharding, PartitionSpec as P
from ecot_jax.config import MeshConfig
from ecot_jax.parallel import LOGICAL_RULES, batch_sharding, make_mesh, param_shardings
from ecot_jax.model import VLA, Decoder, abstract_params, init_params, preset_model_config

assert jax.device_count() == 8, jax.devices()
V, I, B, L = 64, 32, 8, 12
cfg = preset_model_config("tiny", dtype="float32")
model = VLA(cfg, V, I)
key = jax.random.PRNGKey(0)
images = np.asarray(jax.random.randint(jax.random.PRNGKey(1), (B, I, I, 3), 0, 256), np.uint8)
tokens = np.asarray(jax.random.randint(jax.random.PRNGKey(2), (B, L), 6, 40), np.int32)
lengths = np.array([12, 5, 9, 1, 12, 7, 3, 10], np.int32)
mask = np.arange(L)[None] < lengths[:, None]
fwd = lambda p, im, t, m: model.apply(p, im, t, m)

single_params = jax.jit(lambda r: nn.meta.unbox(init_params(r, cfg, V, I)))(key)
dec = Decoder(cfg, V, I, action_base=40, num_codes=20, marker_id=5, eos_id=2, banned_ids=(0, 1))

for shape in ((4, 2, 1), (2, 2, 2)):
    mesh_cfg = MeshConfig(data=shape[0], fsdp=shape[1], tensor=shape[2], shard_threshold=1)
    mesh = make_mesh(mesh_cfg)
    with mesh, nn.logical_axis_rules(LOGICAL_RULES):
        shardings = param_shardings(abstract_params(cfg, V, I), mesh, mesh_cfg)
        params = jax.jit(lambda r: nn.meta.unbox(init_params(r, cfg, V, I)), out_shardings=shardings)(key)
        specs = [s.spec for s in jax.tree_util.tree_leaves(shardings, is_leaf=lambda x: isinstance(x, NamedSharding))]
        assert any("fsdp" in str(s) for s in specs), specs
        if shape[2] > 1:
            assert any("tensor" in str(s) for s in specs), specs
        q = params["params"]["lm"]["layers"]["self_attn"]["q_proj"]["kernel"]
        assert len(q.sharding.device_set) == 8 and q.addressable_shards[0].data.shape != q.shape
        for a, b in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(single_params)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-7)
        host = jax.device_get(params)  # the same values on one device
        ref = np.asarray(jax.jit(fwd)(host, images, tokens, mask))
        bs = lambda nd: batch_sharding(mesh, nd)
        out = jax.jit(fwd, in_shardings=(shardings, bs(4), bs(2), bs(2)), out_shardings=bs(3))(
            params, images, tokens, mask)
        err = float(np.abs(np.asarray(out) - ref).max())
        print("mesh", shape, "forward max |diff|", err)
        assert err < 1e-5, err
        if shape == (4, 2, 1):
            ref_dec = dec(host, images, tokens, lengths, jax.random.PRNGKey(0), 16, 0.0, 2)
            d = dec(params, jax.device_put(images, bs(4)), jax.device_put(tokens, bs(2)),
                    jax.device_put(lengths, bs(1)), jax.random.PRNGKey(0), 16, 0.0, 2)
            np.testing.assert_array_equal(np.asarray(d.tokens), np.asarray(ref_dec.tokens))
            np.testing.assert_array_equal(np.asarray(d.codes), np.asarray(ref_dec.codes))
print("OK")
"""


def test_sharded_forward_and_decode_equal_single_device():
    r = run_py(CODE, devices=8, timeout=900)
    assert r.returncode == 0 and "OK" in r.stdout, r.stdout[-3000:] + r.stderr[-6000:]
    assert r.stdout.count("forward max |diff|") == 2
