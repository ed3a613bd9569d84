"""How big the demo is: the settings of each ``--scale`` (``full`` for ``make demo``)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict


@dataclass(frozen=True)
class DemoScale:
    """Sizes of one demo run; ``full`` is the README's demo, ``tiny`` the test suite's.

    ``frames`` is the number of image frames of a training drive and ``eval_drive_frames``
    that of a validation or testing drive (many short drives, so a model must read the image
    rather than recognise the drive); ``node_drives`` longer drives of ``node_drive_frames``
    are written as bags for the node stage. Every arm sees ``adapter_steps`` x
    ``batch_size`` supervised examples (an ORPO step holds ``batch_size`` pairs).
    """

    train_scenes: int
    val_scenes: int
    test_scenes: int
    frames: int
    width: int
    height: int
    image_max_pixels: int
    decimals: int
    pretrain_steps: int
    adapter_steps: int
    orpo_steps: int
    batch_size: int
    learning_rate: float
    pretrain_learning_rate: float
    lora_r: int
    eval_frames: int
    node_frames: int
    model: Dict[str, object]
    seed: int = 0
    eval_drive_frames: int = 4
    frame_ms: int = 200
    pose_tail_s: float = 8.6
    node_drives: int = 2
    node_drive_frames: int = 20
    pretrain_per_frame: int = 2
    pretrain_batch_size: int = 16
    seeds: int = 1
    # Bins per axis of the compact-format arm. Chosen on the validation split (full scale, same
    # base and 300 steps, SFT on refined language): 256 bins L2 avg 1.30 m, turn-side balanced
    # accuracy 0.84; 64 bins 1.39 m, 0.80 (text format 1.33 m, 0.84). Mean quantisation error
    # at 256: 2 cm in x and y.
    compact_bins: int = 256
    # How the arms train: 'lora' (the paper's) or 'full' (every weight). The vehicle's speed
    # in the prompt (``ego_speed``: records built with --ego-speed, the node reads odometry).
    # Chosen on the validation split (compact arm, SFT on refined language, same base): without
    # the speed, LoRA 300 steps 1.24-1.27 m L2 avg (floors 1.29-1.30 m). With it, LoRA 300
    # steps 1.36 m and text LoRA 1.28 m: their final forward position ignores the speed
    # (r -0.10 and 0.00), this tiny base does not learn to read a number in its prompt under
    # LoRA. Full fine-tuning reads it: lr 5e-4 300 steps 0.91 m, 600 steps 0.64 m (failure
    # 50 %), 900 steps 0.68 m; lr 2e-3 300 steps 0.94 m. The straight line at the frame's own
    # speed scores 0.78 m (61.5 %) on those frames.
    arm_modules: str = 'lora'
    ego_speed: bool = False
    # The trajectory format of the paper's arms (raw and refined SFT, both ORPO arms); one
    # more SFT arm on refined language writes the other format. With the speed in the prompt
    # the text-format arms of this tiny base ignore it (final forward position against the
    # speed: r -0.18-0.11 on the test drives, full fine-tuning, 600 steps; the compact arm
    # 0.95), so the full demo's arms write the compact format.
    arm_format: str = 'text'

    def __post_init__(self) -> None:
        if self.orpo_steps != self.adapter_steps:
            raise ValueError(f'equal budgets: orpo_steps ({self.orpo_steps}) must equal '
                             f'adapter_steps ({self.adapter_steps})')
        if self.arm_format not in ('text', 'compact'):
            raise ValueError(f"arm_format must be 'text' or 'compact', got {self.arm_format!r}")
        if self.arm_modules not in ('lora', 'full'):
            raise ValueError(f"arm_modules must be 'lora' or 'full', got {self.arm_modules!r}")


# decimals=2 in 'full': at 1 decimal the first waypoints of a gentle turn round to 0.0 (57 %
# of the first lateral values in the training records), so greedy decoding commits to "straight"
# before the turn's side is written and the rest extrapolates it. Measured on the validation
# split, same base and steps, SFT on refined language: trajectory turn-side balanced accuracy
# 0.00 -> 0.84, slope sign 0.02 -> 0.66, L2 avg 1.31 -> 1.23 m (floors 1.29-1.30 m).
# pretrain_steps=1600 with learning_rate=8e-4: the base learns to read the image in pretraining
# and the arms then need a larger step to learn to read the speed. Validation split, SFT on
# refined language, 600 steps: base 800 steps / arm lr 5e-4 L2 avg 0.71 m, failure 57.3 %,
# final lateral offset r 0.66; base 1600 / lr 5e-4 0.74 m, r 0.84 (the forward position worse);
# base 1600 / lr 8e-4 0.62 m, 52.1 %, r 0.81 (own-speed line 0.78 m). Base 400 steps: blind.
SCALES = {
    'full': DemoScale(
        train_scenes=96, val_scenes=32, test_scenes=40, frames=16, eval_drive_frames=3,
        width=256, height=192,
        image_max_pixels=128 * 96, decimals=2, pretrain_steps=1600, adapter_steps=600,
        orpo_steps=600, batch_size=8, learning_rate=8e-4, pretrain_learning_rate=1e-3,
        lora_r=32, eval_frames=120, node_frames=40, arm_modules='full', ego_speed=True,
        arm_format='compact',
        model=dict(text_hidden_size=128, text_layers=4, num_attention_heads=4,
                   num_key_value_heads=2, head_dim=32, text_intermediate_size=384,
                   mrope_section=(8, 4, 4), vision_depth=2, vision_hidden_size=64,
                   vision_heads=2, vision_intermediate_size=128, patch_size=16,
                   spatial_merge_size=2, num_position_embeddings=64, rope_theta=10_000.0,
                   deepstack_visual_indexes=(1,), min_pixels=1024, max_pixels=128 * 96,
                   byte_merges=1000)),
    'tiny': DemoScale(
        train_scenes=2, val_scenes=0, test_scenes=2, frames=12, eval_drive_frames=2,
        width=128, height=96, node_drives=1, node_drive_frames=4,
        image_max_pixels=128 * 96, decimals=1, pretrain_steps=2, adapter_steps=2,
        orpo_steps=2, batch_size=2, learning_rate=1e-3, pretrain_learning_rate=1e-3,
        lora_r=8, eval_frames=4, node_frames=3, pretrain_batch_size=2, arm_modules='full',
        ego_speed=True, arm_format='compact',
        model=dict(text_hidden_size=64, text_layers=1, num_attention_heads=2,
                   num_key_value_heads=1, head_dim=32, text_intermediate_size=128,
                   mrope_section=(8, 4, 4), vision_depth=1, vision_hidden_size=32,
                   vision_heads=2, vision_intermediate_size=64, patch_size=16,
                   spatial_merge_size=2, num_position_embeddings=64, rope_theta=10_000.0,
                   deepstack_visual_indexes=(0,), min_pixels=1024, max_pixels=128 * 96,
                   byte_merges=100)),
}
