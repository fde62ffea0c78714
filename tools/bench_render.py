"""Benchmark the JAX ray caster (ecot_jax.sim.render): frames/s against batch size and resolution.

    python tools/bench_render.py --batch 16 64 --size 64 128 [--objects 12] [--repeats 5]
    python tools/bench_render.py --scene kitchen_table ...   # a scene of the sim suite

Timing is pure jit: one warm-up call (compile) is excluded, then `repeats` calls are each
timed with block_until_ready; the best and the median are reported. Runs on whatever
device JAX picks (CPU here, GPU on the accelerator machine). Prints one Markdown table row
per (batch, size) and, with --json FILE, writes the rows as JSON.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

COLOURS = [(0.9, 0.1, 0.1), (0.1, 0.2, 0.9), (0.1, 0.8, 0.2), (0.9, 0.9, 0.2), (0.6, 0.2, 0.7),
           (0.9, 0.5, 0.1), (0.2, 0.8, 0.8), (0.95, 0.95, 0.95), (0.4, 0.25, 0.1), (0.9, 0.4, 0.6)]
SHAPES = ['type="box" size="0.03 0.04 0.025"', 'type="sphere" size="0.035"',
          'type="capsule" size="0.02 0.04"', 'type="cylinder" size="0.035 0.03"',
          'type="ellipsoid" size="0.05 0.03 0.02"']


def tabletop_xml(n_objects: int) -> str:
    """A LIBERO-like tabletop of primitives: table, legs, floor, gripper and n free objects.

    Each object is 3 geoms (a body and two parts), so the visible geom count is 3n + 12.
    """
    objs = []
    for i in range(n_objects):
        c = " ".join(f"{v:.2f}" for v in COLOURS[i % len(COLOURS)])
        s = SHAPES[i % len(SHAPES)]
        objs.append(f'<body name="obj{i}" pos="0 0 1"><freejoint/><geom {s} rgba="{c} 1"/>'
                    f'<geom type="box" size="0.01 0.01 0.03" pos="0.03 0 0.02" rgba="{c} 1"/>'
                    f'<geom type="sphere" size="0.012" pos="-0.03 0 0.03" rgba="{c} 1"/></body>')
    return f"""
<mujoco model="bench_tabletop">
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" diffuse="0.6 0.6 0.6"/>
    <light directional="true" pos="0 0 4" dir="0.3 0.2 -1" diffuse="0.3 0.3 0.3"/>
    <geom name="floor" type="plane" size="3 3 0.1" rgba="0.3 0.3 0.35 1"/>
    <body name="table" pos="0 0 0.875">
      <geom type="box" size="0.5 0.6 0.025" rgba="0.55 0.35 0.2 1"/>
      <geom type="cylinder" size="0.025 0.43" pos="0.45 0.55 -0.45" rgba="0.7 0.7 0.7 1"/>
      <geom type="cylinder" size="0.025 0.43" pos="-0.45 0.55 -0.45" rgba="0.7 0.7 0.7 1"/>
      <geom type="cylinder" size="0.025 0.43" pos="0.45 -0.55 -0.45" rgba="0.7 0.7 0.7 1"/>
      <geom type="cylinder" size="0.025 0.43" pos="-0.45 -0.55 -0.45" rgba="0.7 0.7 0.7 1"/>
    </body>
    {''.join(objs)}
    <body name="gripper" pos="0 0 1.1"><freejoint/>
      <geom name="hand" type="box" size="0.02 0.06 0.02" rgba="0.2 0.2 0.2 1"/>
      <geom type="capsule" size="0.02 0.05" pos="0 0 0.07" rgba="0.95 0.95 0.95 1"/>
      <geom type="capsule" size="0.025 0.1" pos="0 0 0.2" rgba="0.95 0.95 0.95 1"/>
      <geom type="cylinder" size="0.03 0.02" pos="0 0 0.12" rgba="0.3 0.3 0.3 1"/>
      <body name="left_finger" pos="0 0.04 -0.045">
        <geom type="box" size="0.01 0.008 0.025" rgba="0.4 0.4 0.4 1"/></body>
      <body name="right_finger" pos="0 -0.04 -0.045">
        <geom type="box" size="0.01 0.008 0.025" rgba="0.4 0.4 0.4 1"/></body>
    </body>
    <camera name="agentview" pos="0.5886 0 1.4904" quat="0.6380 0.3048 0.3048 0.6380" fovy="45"/>
  </worldbody>
</mujoco>"""


def random_poses(m, n: int, seed: int = 0):
    """n random kinematic states (free bodies on the table) -> geom_xpos, geom_xmat."""
    import mujoco

    rng = np.random.default_rng(seed)
    d = mujoco.MjData(m)
    xpos, xmat = [], []
    for _ in range(n):
        d.qpos[:] = m.qpos0
        for j in range(m.njnt):
            if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
                a = m.jnt_qposadr[j]
                d.qpos[a:a + 3] = [rng.uniform(-0.25, 0.25), rng.uniform(-0.3, 0.3),
                                   rng.uniform(0.93, 1.1)]
                q = rng.normal(size=4)
                d.qpos[a + 3:a + 7] = q / np.linalg.norm(q)
        mujoco.mj_kinematics(m, d)
        xpos.append(d.geom_xpos.copy())
        xmat.append(d.geom_xmat.copy().reshape(-1, 3, 3))
    return np.stack(xpos).astype(np.float32), np.stack(xmat).astype(np.float32)


def load_model(scene: str, n_objects: int):
    import mujoco

    if scene == "synthetic":
        return mujoco.MjModel.from_xml_string(tabletop_xml(n_objects)), "agentview"
    from ecot_jax.sim.scenes import SCENES, build_scene, get_scene

    if scene not in SCENES:
        raise SystemExit(f"error: --scene {scene!r}: use 'synthetic' or a scene of the suite: "
                         f"{', '.join(sorted(SCENES))}")
    return build_scene(get_scene(scene)).mj_model, "agentview"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, nargs="+", default=[16, 64])
    p.add_argument("--size", type=int, nargs="+", default=[64, 128])
    p.add_argument("--objects", type=int, default=12, help="free objects in the synthetic scene")
    p.add_argument("--scene", default="synthetic", help="'synthetic' or a scene name of the sim suite (sim.scenes)")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--chunk", type=int, default=256, help="Renderer batch_chunk")
    p.add_argument("--json", default=None, help="write the rows to this JSON file")
    args = p.parse_args(argv)
    for b in args.batch:
        if b < 1:
            p.error(f"--batch {b}: batch sizes must be >= 1")
    for s in args.size:
        if not 16 <= s <= 1024:
            p.error(f"--size {s}: use 16..1024 (the project uses 64..256)")

    import jax

    from ecot_jax.fsutil import atomic_write_json
    from ecot_jax.parallel import device_name
    from ecot_jax.sim.render import Renderer

    m, camera = load_model(args.scene, args.objects)
    dev = device_name()
    print(f"device: {dev} | jax {jax.__version__} | scene "
          f"{args.scene} | {m.ngeom} geoms", flush=True)
    pool_x, pool_m = random_poses(m, 64)
    rows = []
    print("| batch | size | visible geoms | compile s | best ms | median ms | frames/s |")
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for size in args.size:
        r = Renderer(m, size, size, camera=camera, batch_chunk=args.chunk)
        n_vis = int(r.visible.sum())
        for b in args.batch:
            idx = np.arange(b) % len(pool_x)
            xpos = jax.device_put(pool_x[idx])
            xmat = jax.device_put(pool_m[idx])
            t0 = time.perf_counter()
            jax.block_until_ready(r.render(xpos, xmat))
            compile_s = time.perf_counter() - t0
            times = []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                jax.block_until_ready(r.render(xpos, xmat))
                times.append(time.perf_counter() - t0)
            best, med = min(times), float(np.median(times))
            row = dict(batch=b, size=size, visible_geoms=n_vis, compile_s=round(compile_s, 2),
                       best_ms=round(best * 1e3, 3), median_ms=round(med * 1e3, 3),
                       fps=round(b / best, 1), device=dev)
            rows.append(row)
            print(f"| {b} | {size} | {n_vis} | {compile_s:.1f} | {best * 1e3:.2f} | "
                  f"{med * 1e3:.2f} | {b / best:,.0f} |", flush=True)
    if args.json:
        atomic_write_json(args.json, rows, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
