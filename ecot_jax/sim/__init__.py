"""LIBERO-like task suites simulated in MuJoCo-MJX: assets, scenes, tasks, predicates, env, expert.

    from ecot_jax.sim import get_suite, make_env, make_expert
    suite = get_suite("core")                          # .tasks, .scenes, .tasks_in_scene(scene)
    env = make_env("core", suite.scenes[0], sim_cfg)   # one compiled MJX model per scene
    state = env.settle(env.reset(task_idx, seeds, "standard"))
    expert = make_expert(env); es = expert.init(state)
    es, action, phase = expert.act(es, state, key); state = env.step(state, action)
    env.success(state), env.proprio(state), env.object_positions(state)

Modules: assets (primitive-built objects/fixtures), scenes (SceneSpec -> MJCF -> model),
tasks (TaskSpec, suites, `core`), predicates (jittable goal atoms), env (batched MJX env),
expert (scripted controller with named phases), check (CLI: expert success per task).
`make_env` / `make_expert` import MJX lazily, so task specs can be read without it.
"""

from ecot_jax.sim.tasks import Atom, Place, Primitive, Suite, TaskSpec, get_suite, make_task, register_suite  # noqa: F401


def make_env(*args, **kw):
    """See ecot_jax.sim.env.make_env."""
    from ecot_jax.sim.env import make_env as _m
    return _m(*args, **kw)


def make_expert(*args, **kw):
    """See ecot_jax.sim.expert.make_expert."""
    from ecot_jax.sim.expert import make_expert as _m
    return _m(*args, **kw)
