"""What an experiment file will cost on one H100, from measured parts (tools/BENCHMARKS.md):
training from each preset's measured MFU, evaluation from the measured rollout and decoding
rates, data generation and the scenes' compilation; printed by `sweep --dry-run` (and before
every sweep) against the file's `budget_minutes`.

    rows = estimate(plan)          # per run: steps, samples, PFLOP, training and evaluation minutes
    print_cost(plan, rows)         # the total, and whether it fits the budget
"""

from __future__ import annotations

from ecot_jax import recipes
from ecot_jax.config import Config
from ecot_jax.model.vision import num_patches
from ecot_jax.model.vla import model_flops_per_token
from ecot_jax.sim.tasks import get_suite

# MFU a run of each preset reaches on one H100, for the plan's time estimate: `small` 12.7-15.1%
# (the quick sweep's ecot and dropout runs, 2026-12-15, at batch 64 and bucket 512 with half the
# batch padding), `minivla` 36.6% (tools/bench_train.py, batch 64); `tiny` and `base` are guesses
# between them. Plus about a minute per run for compiling and fitting the tokenizers.
PRESET_MFU = {"tiny": 0.05, "small": 0.13, "base": 0.25, "minivla": 0.37}
RUN_OVERHEAD_MIN = 1.0
# Demonstrations on one GPU host: 200 libero90 demos (20 tasks, 4 scenes, 128x128) took 57 s on
# an H200 with 4 workers, mostly compiling the scenes; all 20 scenes compile in about 3 rounds of
# 8 workers (tools/BENCHMARKS.md)
GEN_MIN_FIXED = 2.5
GEN_S_PER_DEMO = 0.1


def estimate(plan: dict) -> list[dict]:
    """Rough plan: training samples and evaluation episodes per run."""

    rows = []
    for r in plan["runs"]:
        cfg: Config = r["cfg"]
        stages = recipes.stages(r["recipe"], cfg.train, cfg.recipe)
        steps = sum(s for _, s in stages)
        samples = steps * cfg.train.batch_size * recipes.batch_multiplier(r["recipe"])
        suite = plan["eval"].get("suite", cfg.sim.suite)
        try:
            n_tasks = len(plan["eval"].get("tasks") or get_suite(suite).tasks)
        except Exception:
            n_tasks = 0
        episodes = n_tasks * int(plan["eval"].get("seeds", cfg.eval.seeds)) * len(plan["splits"]) * len(r["modes"])
        # Cost: 6N(+attention) FLOPs per token over a typical sequence (image tokens, ~24 prompt
        # tokens, ~250 reasoning tokens when the recipe trains on reasoning, 8 action tokens).

        rec = recipes.get_recipe(r["recipe"])
        reasoning = 250 if rec.trains_reasoning else 0
        if rec.thinking:
            reasoning = (cfg.recipe.think_min + cfg.recipe.think_max) // 2
        if rec.mixes_layouts:  # about half of its samples carry reasoning
            reasoning //= 2
        seq = num_patches(cfg.model, cfg.sim.image_size) + 24 + reasoning + 8
        flops = samples * seq * model_flops_per_token(cfg.model, seq, cfg.tokenizer.text_vocab + 300,
                                                      cfg.sim.image_size)  # forward + backward
        kinds = ["reason" if recipes.parse_mode(m)[0] == "reason" else "direct" for m in r["modes"]]
        seeds = int(plan["eval"].get("seeds", cfg.eval.seeds))
        rows.append({"name": r["name"], "recipe": r["recipe"], "model": cfg.model.preset, "stages": stages,
                     "train_steps": steps, "train_samples": samples, "eval_episodes": episodes, "modes": r["modes"],
                     "eval_minutes_h100": eval_minutes(episodes, kinds, n_tasks, seeds),
                     "train_pflop": flops / 1e15,
                     # at the preset's MFU on one H100 (989 TFLOP/s dense bf16), plus compilation
                     "train_minutes_h100": flops / (PRESET_MFU.get(cfg.model.preset, 0.3) * 989e12) / 60
                     + RUN_OVERHEAD_MIN})
    return rows


# Evaluation cost, for the plan's estimate, from measured parts (tools/BENCHMARKS.md):
# - direct: 4,500 libero90 episodes (50 seeds x 90 tasks, 20 workers) took 336.7 s cold on an
#   H200 (session 12), ~140 s of it the scenes' compilation; a second evaluation finds them
#   in the compilation cache (estimated 180-200 s, not measured on a GPU);
# - reason: `small` decodes 308 reasoning tokens at batch 256 in 217-258 ms on the H200; an
#   episode makes at most max_steps / 10 decisions (about 40).
EVAL_DIRECT_EPISODES_PER_S = 4500 / 190.0
EVAL_COMPILE_MIN_PER_VARIANT = 2.5  # the 20 scenes' programs, once per machine and scene variant
REASON_S_PER_DECISION_ROUND = 0.25  # one batched reasoning decision of a scene's ~225 episodes
DECISION_ROUNDS_PER_EPISODE = 40


def eval_minutes(episodes: int, mode_kinds: list[str], n_tasks: int, seeds: int) -> float:
    """Estimated GPU minutes of a run's evaluations (one entry of `mode_kinds` per mode:
    `direct` or `reason`), the scenes' compilation left out (EVAL_COMPILE_MIN_PER_VARIANT)."""
    per_mode = episodes / max(len(mode_kinds), 1)
    total = 0.0
    for kind in mode_kinds:
        s = per_mode / EVAL_DIRECT_EPISODES_PER_S
        if kind == "reason":  # the scenes' waves decode one after another on the one card
            waves = per_mode / max(min(n_tasks * seeds, 225), 1)
            s += waves * DECISION_ROUNDS_PER_EPISODE * REASON_S_PER_DECISION_ROUND
        total += s
    return total / 60


def print_cost(plan: dict, rows: list[dict]) -> None:
    """Print the plan's GPU cost on one H100: data generation, training, the scenes'
    compilation, the evaluations and the reference policies; and the file's budget."""
    g = plan.get("generate")
    n_tasks = len(plan["eval"].get("tasks") or get_suite(g["suite"] if g else plan["runs"][0]["cfg"].sim.suite).tasks)
    gen = 0.0 if not g else GEN_MIN_FIXED + g["demos_per_task"] * n_tasks * GEN_S_PER_DEMO / 60
    train_m = sum(r["train_minutes_h100"] for r in rows)
    eval_m = sum(r["eval_minutes_h100"] for r in rows)
    compile_m = EVAL_COMPILE_MIN_PER_VARIANT * (1 + ("perturb_distractors" in plan["splits"]))
    n_ref = len((plan.get("study") or {}).get("references") or [])
    ref_seeds = plan["eval"].get("reference_seeds") or plan["eval"].get("seeds", 1)
    ref_m = n_ref * eval_minutes(n_tasks * int(ref_seeds) * len(plan["splits"]), ["direct"], n_tasks, int(ref_seeds))
    total = gen + train_m + eval_m + compile_m + ref_m
    print(f"GPU estimate (one H100): data {gen:.0f} min, training {train_m:.0f} min, evaluation {eval_m:.0f} min "
          f"+ {compile_m:.0f} min compiling scenes, references {ref_m:.0f} min: total {total:.0f} min "
          f"({total / 60:.1f} h)")
    budget = plan.get("budget_minutes")
    if budget:
        verdict = "within" if total <= budget else f"OVER by {total - budget:.0f} min"
        print(f"budget {budget:.0f} min: {verdict}")
