"""Write one simulator moment to disk: MJCF, qpos, and our renderer's RGB, depth, segmentation.

    python -m ecot_jax.sim.snapshot --suite core --task 0 --seed 3 [--split standard] \
        [--steps 20] --out snap/

Resets the task (index into the suite, or its name), settles it (sim.settle_steps no-op
steps), runs the scripted expert for --steps control steps, then writes into --out:
`scene.xml` (the scene's MJCF; `mujoco.MjModel.from_xml_path` loads it), `qpos.npy` (MuJoCo
qpos now; with `mocap_pos.npy`, MuJoCo's mocap_pos, where the scene's fixtures move per episode:
set both, then `mj_kinematics`), `camera.txt` (the camera's name), `rgb.png`, `depth.npy` (float32 z-depth, m),
`segmentation.npy` (int32 geom id, -1 background) and `geoms.json` (geom id -> body name
and object name). With no stepping at all (--steps 0 and sim.settle_steps=0) the state is
the host-side initial qpos and MJX is not compiled. Every file is written atomically.
"""

from __future__ import annotations

import io
import json
import os
from typing import Optional

import imageio.v3 as iio
import jax
import mujoco
import numpy as np

from ecot_jax.cli import log, main_wrapper, make_parser, resolve_config
from ecot_jax.errors import UserError
from ecot_jax.fsutil import atomic_write_bytes
from ecot_jax.sim.render import make_renderer
from ecot_jax.sim.tasks import SPLITS, get_suite, uses_pool

CAMERA = "agentview"


def _npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a)
    return buf.getvalue()


def _png_bytes(rgb: np.ndarray) -> bytes:
    return iio.imwrite("<bytes>", rgb, extension=".png")


def write_snapshot(out_dir: str, xml: str, qpos: np.ndarray, camera: str, rgb: np.ndarray,
                   depth: np.ndarray, seg: np.ndarray, geoms: list[dict],
                   mocap_pos: Optional[np.ndarray] = None) -> None:
    """Write the snapshot files into out_dir (created if missing), each atomically;
    `mocap_pos.npy` too where the scene's fixtures are mocap bodies (they move per episode)."""
    os.makedirs(out_dir, exist_ok=True)
    atomic_write_bytes(os.path.join(out_dir, "scene.xml"), xml.encode())
    atomic_write_bytes(os.path.join(out_dir, "qpos.npy"), _npy_bytes(np.asarray(qpos, np.float64)))
    if mocap_pos is not None and len(mocap_pos):
        atomic_write_bytes(os.path.join(out_dir, "mocap_pos.npy"), _npy_bytes(np.asarray(mocap_pos, np.float64)))
    atomic_write_bytes(os.path.join(out_dir, "camera.txt"), (camera + "\n").encode())
    atomic_write_bytes(os.path.join(out_dir, "rgb.png"), _png_bytes(np.asarray(rgb, np.uint8)))
    atomic_write_bytes(os.path.join(out_dir, "depth.npy"), _npy_bytes(np.asarray(depth, np.float32)))
    atomic_write_bytes(os.path.join(out_dir, "segmentation.npy"), _npy_bytes(np.asarray(seg, np.int32)))
    atomic_write_bytes(os.path.join(out_dir, "geoms.json"), json.dumps(geoms, indent=1).encode())


def _pick_task(suite, task: str):
    names = [t.name for t in suite.tasks]
    if task.lstrip("-").isdigit():
        i = int(task)
        if not 0 <= i < len(suite.tasks):
            raise UserError(f"--task {task}: suite {suite.name!r} has tasks 0..{len(suite.tasks) - 1}")
        return suite.tasks[i]
    for t in suite.tasks:
        if task in (t.name, getattr(t, "instruction", None)):
            return t
    raise UserError(f"--task {task!r} is not a task of suite {suite.name!r}: give an index "
                    f"0..{len(suite.tasks) - 1} or a name, e.g. {names[:3]}")


def snapshot(suite_name: str, task: str, seed: int, split: str, steps: int, out_dir: str,
             sim_cfg) -> dict:
    """Run the snapshot and write it; returns a small summary dict."""

    from ecot_jax.sim.env import make_env

    if split not in SPLITS:
        raise UserError(f"--split {split!r} is not valid; use one of {', '.join(SPLITS)}")
    if seed < 0:
        raise UserError(f"--seed {seed} must be >= 0")
    if steps < 0:
        raise UserError(f"--steps {steps} must be >= 0")
    try:
        suite = get_suite(suite_name)
    except KeyError as e:
        raise UserError(str(e).strip("'\"")) from None
    spec = _pick_task(suite, task)
    env = make_env(suite_name, spec.scene, sim_cfg, distractors=uses_pool(split))
    task_idx = env.tasks.index(spec)
    r = make_renderer(env.mj_model, sim_cfg, CAMERA)
    m = env.mj_model
    settle = int(sim_cfg.settle_steps)
    if steps == 0 and settle == 0:  # host path: the initial state, no MJX compile
        d = mujoco.MjData(m)
        env.set_init(d, task_idx, seed, split)
        mujoco.mj_kinematics(m, d)
        qpos, mocap = np.array(d.qpos), np.array(d.mocap_pos)
        out = r.render(d.geom_xpos[None], d.geom_xmat[None])
    else:
        from ecot_jax.sim.expert import make_expert

        state = env.reset_host(np.array([task_idx], np.int32), np.array([seed], np.int32), split)  # stepped next
        if settle:
            state = env.settle(state, settle)
        expert = make_expert(env)
        es = expert.init(state)
        key = jax.random.PRNGKey(seed)
        for _ in range(steps):
            key, sub = jax.random.split(key)
            es, action, _ = expert.act(es, state, sub)
            state = env.step(state, action)
        qpos = np.asarray(jax.device_get(state.data.qpos[0]), np.float64)
        mocap = np.asarray(jax.device_get(state.data.mocap_pos[0]), np.float64)
        out = r.render_data(state.data)
    out = jax.device_get(out)
    geoms = [{"id": i, "name": mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, i) or "",
              "body": r.geom_names[i], "object": r.geom_objects[i], "visible": bool(r.visible[i])}
             for i in range(m.ngeom)]
    write_snapshot(out_dir, env.cs.xml, qpos, CAMERA, out["rgb"][0], out["depth"][0], out["seg"][0],
                   geoms, mocap_pos=mocap)
    seg = out["seg"][0]
    visible = sorted({r.geom_objects[g] for g in np.unique(seg) if g >= 0})
    return {"task": spec.name, "scene": spec.scene, "task_idx": task_idx, "steps": steps,
            "settle": settle, "visible_objects": visible}


@main_wrapper
def main(argv: Optional[list[str]] = None) -> int:
    p = make_parser("python -m ecot_jax.sim.snapshot", __doc__.splitlines()[0])
    p.add_argument("--suite", default=None, help="task suite (default: sim.suite of the config)")
    p.add_argument("--task", required=True, help="task index in the suite, or its name")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--split", default=None, help="standard | perturb | perturb_distractors (default: sim.split)")
    p.add_argument("--steps", type=int, default=0, help="expert control steps after settling")
    args = p.parse_args(argv)
    if not args.out:
        raise UserError("--out DIR is required (the snapshot's output directory)")
    cfg = resolve_config(args, echo=False)
    suite = args.suite or cfg.sim.suite
    split = args.split or cfg.sim.split
    summary = snapshot(suite, args.task, args.seed, split, args.steps, args.out, cfg.sim)
    log.info("snapshot of %s (scene %s, seed %d, %s) after %d steps -> %s; visible: %s",
             summary["task"], summary["scene"], args.seed, split, args.steps, args.out,
             ", ".join(summary["visible_objects"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
