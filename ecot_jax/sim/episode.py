"""Episodes in chunks of control steps: the loop that rollout, data.generate and sim.check share.

An episode is `sim.settle_steps` no-op steps (gripper open; the step counter and success
flags are reset after the last one), then up to `sim.max_steps` control steps; its goal is
checked after every step. Each scene compiles its physics once: the initial states come from
`env.reset_host` and the settling no-ops run through the same chunk program as the steps
after them.

    program = closed_loop_program(env, act, length=20, settle=10, record=None, freeze_done=True)
    #   act(carry, state, const, x, t) -> (carry, action [B, 7], aux)
    (state, carry), records = program(state, carry, const, t0)   # steps t0 .. t0+length-1

        a policy acting inside the program (the scripted expert): sim.check, data.generate
        (which records each step: `record`)

    runner = OpenLoopRunner(env)
    state = runner.settle(state, chunk=10)                        # the settling no-ops
    state, succeeded = runner.run(state, actions, succeeded, n)  # the first n of actions [B, K, 7]
    expert_state, plan = runner.plan(expert, expert_state, state, rng, steps)   # on a copy

        actions decided outside, between chunks (a policy's chunk, the expert-chunk ceiling):
        the evaluation harness

The two share the settling semantics (`settle_masked`, `env.end_settle`); they are two
programs because an open-loop chunk takes its actions as an input and may end early (a short
last chunk), while a closed-loop chunk computes them from the state at every step.
"""

from __future__ import annotations

from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np

from ecot_jax.sim.env import NOOP, Env, end_settle


def settle_masked(t, settle: int, action, carry_old, carry_new):
    """Step t of a scanned episode whose first `settle` steps are the settling no-ops:
    (settling?, the action to execute [B,7], the controller state to keep). While settling the
    action is NOOP and the controller (the expert) does not advance."""
    settling = t < settle
    action = jnp.where(settling, jnp.asarray(NOOP, jnp.float32)[None], action)
    return settling, action, jax.tree.map(lambda a, b: jnp.where(settling, a, b), carry_old, carry_new)


def closed_loop_program(env: Env, act: Callable, length: int, settle: int = 0, observe: Optional[Callable] = None,
                        record: Optional[Callable] = None, freeze_done: bool = False, step: Optional[Callable] = None,
                        step_inputs: Optional[Callable] = None):
    """A jitted fn(state, carry, const, t0) -> ((state, carry), records): `length` control steps
    from episode step t0 (settling included: steps t < `settle` are the no-ops), the action of
    each computed in the program from the state by `act(carry, state, const, x, t) -> (carry,
    action f32[B, 7], aux)`; `x` is the step's row of `step_inputs(const)` ([length, ...], e.g.
    per-step keys; None without it).

    Recording (optional): `observe(state) -> dict` reads the state the action is chosen in
    (camera, positions), `record(observed, after, action, aux, settling) -> dict` completes the
    step's record with the state after it (and after the settle's reset) and the executed
    action (the no-op while settling); the scan stacks records to [length, B, ...]. `freeze_done`: an episode that is done
    (success, or max_steps reached) keeps its result, as a chunk may run past max_steps.
    `step` replaces `env.step` (the same function vmapped by the caller)."""
    S = int(settle)
    env_step = step or env.step

    @jax.jit
    def program(state, carry, const, t0):
        def body(c, inputs):
            st, cr = c
            x, t = inputs
            seen = observe(st) if observe is not None else None
            cr2, a, aux = act(cr, st, const, x, t)
            settling, a, cr = settle_masked(t, S, a, cr, cr2)
            prev = st
            st = env_step(st, a)
            if freeze_done:
                frozen = prev.done & ~settling
                st = st._replace(success=jnp.where(frozen, prev.success, st.success),
                                 done=jnp.where(frozen, True, st.done))
            st = end_settle(st, t == S - 1)
            rec = record(seen, st, a, aux, settling) if record is not None else None
            return (st, cr), rec

        ts = t0 + jnp.arange(length, dtype=jnp.int32)
        xs = step_inputs(const) if step_inputs is not None else None
        return jax.lax.scan(body, (state, carry), (xs, ts))

    program.settle = S
    return program


class OpenLoopRunner:
    """The open-loop chunk program of one scene: actions decided outside (between chunks) run
    `K` at a time; sticky success per environment, checked after every step."""

    def __init__(self, env: Env):
        self.env = env

        def run_chunk(state, actions, succeeded, n_valid):
            # actions [B, K, 7]: the first n_valid steps run (the rest leave the state as it
            # is, so a short last chunk or a settle of any length needs no other program);
            # returns the state after them and sticky success per env.
            def body(carry, xs):
                st, ok = carry
                a, live = xs
                st = jax.lax.cond(live, lambda s_: env.step(s_, a), lambda s_: s_, st)
                ok = ok | (live & env.success(st))
                return (st, ok), None

            live = jnp.arange(actions.shape[1]) < n_valid
            (state, succeeded), _ = jax.lax.scan(body, (state, succeeded), (jnp.swapaxes(actions, 0, 1), live))
            return state, succeeded

        self._run_chunk = jax.jit(run_chunk)
        self._plans: dict[int, Callable] = {}

    def run(self, state, actions, succeeded, n_valid: int):
        """Run the first `n_valid` of `actions` [B, K, 7]: (state, sticky success [B])."""
        return self._run_chunk(state, actions, succeeded, np.int32(n_valid))

    def settle(self, state, steps: int, chunk: int = 10):
        """`steps` settling no-ops run `chunk` at a time (the program of the decisions' chunks),
        then the settle's reset of the step counter and the success flags."""
        n = int(steps)
        if n <= 0:
            return state
        b = state.step.shape[0]
        k = max(1, int(chunk))
        noop = jnp.broadcast_to(jnp.asarray(NOOP, jnp.float32), (b, k, 7))
        ok = jnp.zeros((b,), bool)
        for t in range(0, n, k):
            state, _ = self.run(state, noop, ok, min(k, n - t))
        return end_settle(state)

    def plan(self, expert, expert_state, state, rng, steps: int):
        """`expert`'s next `steps` actions, planned closed loop on a copy of `state` (which is a
        value and stays as it is): (expert state after the plan, actions f32[B, steps, 7])."""
        if steps not in self._plans:
            act, step = jax.vmap(expert.act_single), jax.vmap(self.env.step_single)

            def plan(es, st, key):
                def body(carry, k):
                    es_, st_ = carry
                    es_, a, _ = act(es_, st_, jax.random.split(k, st_.step.shape[0]))
                    return (es_, step(st_, a)), a

                (es, _), actions = jax.lax.scan(body, (es, st), jax.random.split(key, steps))
                return es, jnp.swapaxes(actions, 0, 1)

            self._plans[steps] = jax.jit(plan)
        return self._plans[steps](expert_state, state, rng)
