"""Shared pytest setup: CPU only, quiet logs, small thread pools (tests run on 2 CPU cores)."""

import os
import sys

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=true")
# Compilation dominates the suite: share compiled programs between tests and subprocesses.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(os.environ.get("TMPDIR", "/tmp"), "ecot_jax_test_jit_cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)


def run_py(code: str, devices: int = 8, timeout: float = 600, env_extra: dict | None = None):
    """Run `code` in a fresh Python with `devices` fake CPU devices; returns CompletedProcess."""
    import subprocess

    env = dict(os.environ)
    env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
    env["JAX_PLATFORMS"] = "cpu"
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    env.update(env_extra or {})
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout, env=env)


def write_synthetic_dataset(path: str, episodes_per_task: int = 2, steps: int = 40, image_size: int = 32,
                            seed: int = 0) -> str:
    """A small dataset whose actions are predictable from the image and the instruction.

    Four tasks, each with its own image colour and its own constant motion (so each task's
    10-step chunks are the same until the episode's last 9 steps, whose padded chunks the
    image's step-dependent band tells apart); every step carries a reasoning record (one step
    per task left without, to exercise the "no reasoning" paths). A nonzero `seed` turns each
    task's motion a little (a different dataset of the same kind); seed 0 is the one above.
    """
    import numpy as np

    from ecot_jax.data.schema import ReasoningRecord
    from ecot_jax.data.store import DatasetWriter

    rng = np.random.default_rng(seed)
    tasks = [("put the black bowl on the plate", (200, 40, 40), [0.5, 0.0, -0.3]),
             ("open the top drawer of the cabinet", (40, 200, 40), [-0.5, 0.4, 0.0]),
             ("turn on the stove", (40, 40, 200), [0.0, -0.6, 0.5]),
             ("put the ketchup in the basket", (200, 200, 40), [0.3, 0.3, 0.3])]
    w = DatasetWriter(path, image_size=image_size, overwrite=True)
    for ti, (instr, colour, direction) in enumerate(tasks):
        if seed:
            direction = list(np.asarray(direction) + rng.uniform(-0.2, 0.2, 3))
        for d in range(episodes_per_task):
            img = np.zeros((steps, image_size, image_size, 3), np.uint8)
            img[:] = colour
            img[:, : image_size // 4] = (255 * (np.arange(steps)[:, None, None] / steps)).astype(np.uint8)[..., None]
            t = np.arange(steps) / steps
            act = np.zeros((steps, 7), np.float32)
            act[:, :3] = np.asarray(direction, np.float32)
            act[:, 3:6] = 0.1 * np.asarray(direction[::-1], np.float32)
            act[:, 6] = 1.0 if ti % 2 else -1.0
            prop = np.zeros((steps, 8), np.float32)
            prop[:, :3] = np.cumsum(act[:, :3], 0) * 0.05
            reasoning = []
            for s in range(steps):
                if s == steps - 1 and d == 0:
                    reasoning.append(None)
                    continue
                phase = "grasp the object" if t[s] < 0.5 else "move the object to the goal"
                reasoning.append(ReasoningRecord(
                    plan=("move to the object", "grasp the object", "move the object to the goal"),
                    subtask_reason=f"the object is not yet at the goal for {instr}", subtask=phase,
                    move_reason="the goal is ahead of the gripper, thus the robot should move forward",
                    move="move forward" if t[s] < 0.5 else "move forward, close gripper",
                    gripper=(int(5 + s), int(10 + ti)),
                    bboxes=(("black bowl", (2, 3, 10, 12)), ("plate", (12, 14, 20, 25)))))
            w.add_episode(img, act, prop, instr, task=f"task{ti}", reasoning=reasoning,
                          file_path=f"synthetic/task{ti}.hdf5", demo_id=d)
    w.close()
    return path
