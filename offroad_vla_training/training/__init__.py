"""Training: configs, collators, LoRA SFT and ORPO, the tiny test model."""
