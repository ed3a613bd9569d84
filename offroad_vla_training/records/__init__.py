"""Records: SFT records and ORPO preference pairs (with hard negatives) from frames."""
