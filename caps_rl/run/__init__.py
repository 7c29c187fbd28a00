"""A run directory and what is in it: the layout, the trainer state, the seeding rule, the buffer.

- ``state``: the run-dir layout (state.pt, the round data logs), the atomic writers, the resume
  checks' helpers, ``load_state`` and ``round_logs`` (what a finished run is read back with).
- ``seeding``: every phase and every episode seeded from (run seed, round, label) alone.
- ``buffer``: a run's replay buffer opened read-only from its last complete checkpoint.
"""
