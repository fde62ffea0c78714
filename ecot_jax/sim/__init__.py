"""LIBERO-like task suites simulated in MuJoCo-MJX (see env.py for the batched env API).

    from ecot_jax.sim import make_env, get_suite, make_expert
"""

from ecot_jax.sim.tasks import Atom, Place, Primitive, Suite, TaskSpec, get_suite, make_task, register_suite  # noqa: F401


def make_env(*args, **kw):
    from ecot_jax.sim.env import make_env as _m
    return _m(*args, **kw)


def make_expert(*args, **kw):
    from ecot_jax.sim.expert import make_expert as _m
    return _m(*args, **kw)
