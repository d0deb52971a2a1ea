"""The evaluator: seeded evaluation episodes and matches of learned and hand-crafted policies."""
