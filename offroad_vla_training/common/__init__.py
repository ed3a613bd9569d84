"""Helpers every layer shares: atomic files, JSONL, progress bars, numbers, child processes."""
