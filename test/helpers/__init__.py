"""Processes and test doubles the planner-node tests and benchmarks start."""
