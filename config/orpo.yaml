# Terrain-aware ORPO of the planner VLM: python -m offroad_vla_training.orpo \
#     --config config/orpo.yaml --train_file PAIRS.jsonl [--field value ...]
# Every field can be overridden on the command line; `--help` lists them all.
# Source of the defaults: the authors' published LLaMA-Factory config
# orad3d_qwen3vl_2b_lora_orpo.yaml (DESIGN.md section 7). "LLaMA-Factory default" marks values
# their config leaves to that framework's defaults (assumed, configurable).

model_name_or_path: Qwen/Qwen3-VL-2B-Instruct   # authors' config (base model)
train_file: ''            # build_orpo output; required
eval_file: ''             # optional held-out pairs, evaluated every eval_steps
output_dir: runs/orpo
# authors' config: ORPO starts from the base model, not from the SFT adapter (ORPO already
# holds the SFT term). Set an SFT output folder here to continue from it instead.
init_adapter: ''
orpo_lambda: 0.1          # authors' config: pref_beta 0.1 with pref_loss orpo

train_modules: lora       # authors' config: finetuning_type lora
lora_r: 32                # authors' config: lora_rank 32
lora_alpha: 64            # LLaMA-Factory default: 2 x rank
lora_dropout: 0.0         # LLaMA-Factory default
# authors' config: lora_target all = every linear layer of the language model (never vision)
lora_target_modules: [q_proj, k_proj, v_proj, o_proj, gate_proj, up_proj, down_proj]

learning_rate: 1.0e-4     # authors' config
lr_scheduler_type: cosine # authors' config
warmup_ratio: 0.1         # authors' config
num_train_epochs: 10      # authors' config
max_steps: -1             # -1: run num_train_epochs
per_device_train_batch_size: 8   # authors' config (pairs; one packed row each)
gradient_accumulation_steps: 2   # authors' config
weight_decay: 0.0         # LLaMA-Factory default
max_grad_norm: 1.0        # LLaMA-Factory default
bf16: auto                # authors' config: bf16 true; auto = bf16 where the GPU supports it
gradient_checkpointing: true     # LLaMA-Factory default
seed: 0

image_max_pixels: 65536   # authors' config
max_length: 0             # 0: no truncation

logging_steps: 10         # LLaMA-Factory example configs
save_steps: 500           # LLaMA-Factory example configs
save_total_limit: 3
eval_steps: 0
resume_from_checkpoint: ''
dataloader_num_workers: 2
device: auto
