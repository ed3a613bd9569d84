"""Evaluation: metrics, predictions (in-process or through the node), replay, reports."""
