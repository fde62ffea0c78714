"""Evaluation in the simulator: policies behind one interface (`policy`), the scene runner and
its episodes (`harness`), the resume journal (`journal`), results, reports and videos
(`report`). `ecot_jax.rollout` puts them together (`evaluate`, the parallel fan-out, the CLI)."""
