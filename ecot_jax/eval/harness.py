"""The evaluation harness: one scene's environments, camera and chunk programs (`SceneRunner`),
and one wave of episodes of any policy (`run_episodes`), with the waves an evaluation splits a
scene into (`scene_waves`).

    runner = SceneRunner(suite, scene, sim_cfg)      # scene_runners(): built once per process and settings
    res = run_episodes(runner, policy, task_idx, seeds, split, rng_seed=w0, video=2)
    res["success"], res["success_step"], res["frames"], ...

Protocol (PAPER.md): the same initial states for every policy, seeded by (task, seed, split);
`sim.settle_steps` no-op steps; then repeatedly: the policy decides (on the camera image, or the
experts on the simulator's state), its chunk runs open loop; success as soon as the goal holds
(checked every control step, and sticky); failure after `sim.max_steps` steps.
"""

from __future__ import annotations

import time
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np

from ecot_jax.sim.env import make_env
from ecot_jax.sim.episode import OpenLoopRunner
from ecot_jax.sim.expert import make_expert
from ecot_jax.sim.render import Renderer

EXPERT_FRAME_EVERY = 10  # control steps between video frames of the expert (a policy's: its chunk)


class SceneRunner:
    """Env + renderer + the open-loop chunk program (`sim.episode.OpenLoopRunner`) of one scene
    of a suite, and its noiseless scripted expert (built on first use)."""

    def __init__(self, suite: str, scene: str, sim_cfg, distractors: bool = False):
        self.env = make_env(suite, scene, sim_cfg, distractors=distractors)
        self.sim_cfg = sim_cfg
        self.expert = None  # the scripted expert, built on first use
        self.renderer = Renderer(self.env.mj_model, height=sim_cfg.image_size, width=sim_cfg.image_size,
                                 camera="agentview")
        self.episodes = OpenLoopRunner(self.env)
        self.render = jax.jit(lambda st: self.renderer.render_data(st.data)["rgb"])

    def get_expert(self):
        """The scene's scripted expert, noiseless (built on first use)."""
        if self.expert is None:
            self.expert = make_expert(self.env, noise=0.0)
        return self.expert

    def plan(self, expert_state, state, rng, steps: int):
        """The expert's next `steps` actions, planned closed loop on a copy of `state`:
        (expert state after the plan, actions f32[B, steps, 7])."""
        return self.episodes.plan(self.get_expert(), expert_state, state, rng, steps)

    def run_chunk(self, state, actions, succeeded, n_valid: int):
        return self.episodes.run(state, actions, succeeded, n_valid)

    def reset(self, task_idx: np.ndarray, seeds: np.ndarray, split: str, chunk: int = 10):
        """Initial states, settled by `sim.settle_steps` no-op steps run `chunk` at a time."""
        return self.episodes.settle(self.env.reset_host(task_idx, seeds, split), self.sim_cfg.settle_steps, chunk)


_RUNNERS: dict[tuple, dict[str, SceneRunner]] = {}  # (suite, sim config) -> scene -> runner, per process


def scene_runners(suite: str, sim_cfg) -> dict[tuple[str, bool], SceneRunner]:
    """The runners this process has built for a suite and simulator settings, by (scene, with
    the distractor pool): an
    evaluation adds the scenes it builds, and a later one (the curve tool's next checkpoint)
    finds their programs compiled."""
    return _RUNNERS.setdefault((suite, sim_cfg), {})


def run_episodes(runner: SceneRunner, policy, task_idx: np.ndarray, seeds: np.ndarray, split: str,
                 rng_seed: int = 0, video: int = 0,
                 on_chunk: Optional[Callable[[int, int], None]] = None,
                 on_ready: Optional[Callable[[], None]] = None) -> dict:
    """Run one wave of episodes to success or `max_steps`; returns per-episode results.
    `policy` sees images (`policy(images, instructions, rng)`) or, with `uses_state`, the
    simulator's state (the experts: `start` / `act_state`). `on_chunk(steps so far, episodes
    solved so far)` is called after every executed chunk, `on_ready()` once the first
    decision's inputs are ready (the scene's programs compiled)."""
    env, sim_cfg = runner.env, runner.sim_cfg
    instructions = [env.tasks[int(t)].instruction for t in task_idx]
    chunk = int(getattr(policy, "chunk", 1))
    uses_state = bool(getattr(policy, "uses_state", False))
    t_enter = time.perf_counter()
    ready_s = None  # reset, settle and the first render (with their compilation): until the first decision
    state = runner.reset(task_idx, seeds, split, chunk=chunk)
    b = len(task_idx)
    succeeded = jnp.zeros((b,), bool)
    success_step = np.full(b, -1, np.int64)
    t = 0
    decisions = 0
    policy_time = 0.0  # over the timed calls: every call but a wave's first (it may compile)
    timed = 0
    first_call_s = 0.0
    tokens = []
    frames: list[np.ndarray] = []  # with `video`: the first `video` envs' images, at frame_steps
    overlays: list[list[str]] = []
    frame_steps: list[int] = []
    rng = jax.random.PRNGKey(rng_seed)
    sample = None  # (the first image [1, H, W, 3], its instruction): what batch-1 timing decides on
    carry = policy.start(runner, state) if uses_state else None
    if hasattr(policy, "reset_history"):  # new episodes: no previous decisions to draft from
        policy.reset_history()
    while t < sim_cfg.max_steps:
        if uses_state:  # the experts read the state; a frame at each decision (the closed loop's: every 10 steps)
            if video and t % max(chunk, EXPERT_FRAME_EVERY) == 0:
                frames.append(np.asarray(runner.render(state)[:video]))
                overlays.append([""] * min(video, b))
                frame_steps.append(t)
            inputs = state
        else:
            inputs = images = runner.render(state)
        rng, k = jax.random.split(rng)
        if ready_s is None:
            jax.block_until_ready(inputs)
            ready_s = time.perf_counter() - t_enter
            if on_ready is not None:
                on_ready()
        t0 = time.perf_counter()
        if uses_state:
            carry, out = policy.act_state(runner, carry, state, k)
        else:
            out = policy(images, instructions, k)
        jax.block_until_ready(out.actions)
        dt = time.perf_counter() - t0
        if not uses_state and sample is None:
            sample = (np.asarray(images[:1]), instructions[0])
        acts = jnp.asarray(out.actions)
        info = out.info
        if decisions == 0:
            first_call_s = dt
        else:
            policy_time += dt
            timed += 1
        decisions += 1
        if not uses_state:
            tokens.append(np.asarray(info.get("tokens", np.zeros(b))))
            if video:
                frames.append(np.asarray(images[:video]))
                frame_steps.append(t)
                if "generated" in info and hasattr(policy, "texts"):
                    overlays.append(policy.texts(np.asarray(info["generated"])[:video], np.asarray(info["tokens"])[:video]))
                else:
                    overlays.append([""] * min(video, b))
        k_steps = min(acts.shape[1], sim_cfg.max_steps - t)
        before = np.asarray(succeeded)
        state, succeeded = runner.run_chunk(state, acts, succeeded, k_steps)
        now = np.asarray(succeeded)
        newly = now & ~before
        success_step[newly] = t + k_steps
        t += k_steps
        if on_chunk is not None:
            on_chunk(t, int(now.sum()))
        if now.all():
            break
    if video and frames:  # the final state, so that the last chunk's outcome is on screen
        frames.append(np.asarray(runner.render(state)[:video]))
        overlays.append([""] * min(video, b))
        frame_steps.append(t)
    if timed == 0:  # one decision only: its time is all there is
        policy_time, timed = first_call_s, decisions
    return {"success": np.asarray(succeeded), "success_step": success_step, "decisions": decisions,
            "policy_time": policy_time, "timed_decisions": timed, "first_call_s": first_call_s, "tokens": np.concatenate(tokens) if tokens else np.zeros(0),
            "frames": frames, "overlays": overlays, "frame_steps": frame_steps, "steps": t, "sample": sample,
            "ready_s": ready_s if ready_s is not None else time.perf_counter() - t_enter}


def scene_waves(suite, scene: str, wanted, seeds: np.ndarray, batch: int = 0):
    """The waves `evaluate` runs in one scene (each split the same): its wanted tasks x seeds,
    in waves of `batch` environments (0 = the whole scene), as (offset, task indices within the
    scene, seeds) per wave; [] when no task of the scene is wanted."""
    idx = [i for i, t in enumerate(suite.tasks_in_scene(scene)) if t.name in wanted]
    if not idx:
        return []
    tix = np.repeat(idx, len(seeds)).astype(np.int32)
    sds = np.tile(seeds, len(idx)).astype(np.int32)
    step = batch or len(tix)
    return [(w0, tix[w0:w0 + step], sds[w0:w0 + step]) for w0 in range(0, len(tix), step)]


def wave_instructions(suite, task_names, n_seeds: int, batch: int = 0) -> list[list[str]]:
    """The instructions of every wave `evaluate` runs for these tasks of `suite` with seeds
    0..n_seeds-1 (what its policy calls are given)."""
    wanted, seeds = set(task_names), np.arange(n_seeds)
    return [[suite.tasks_in_scene(scene)[i].instruction for i in tix]
            for scene in suite.scenes for _, tix, _ in scene_waves(suite, scene, wanted, seeds, batch)]
