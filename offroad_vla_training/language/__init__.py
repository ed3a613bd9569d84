"""Language: the two-stage refinement of captions into action-aligned descriptions."""
