# SFT of the planner VLM: python -m offroad_vla_training.sft --config config/sft.yaml \
#     --train_file RECORDS.jsonl [--field value ...]
# Every field can be overridden on the command line; `--help` lists them all.
# Source of the defaults: the authors' published LLaMA-Factory config
# orad3d_qwen3vl_2b_lora_sft_v2_refine.yaml (DESIGN.md section 7). "LLaMA-Factory default"
# marks values their config leaves to that framework's defaults (assumed, configurable).

model_name_or_path: Qwen/Qwen3-VL-2B-Instruct   # authors' config (base model)
train_file: ''            # build_sft output (--language refined); required
eval_file: ''             # optional held-out records, evaluated every eval_steps
output_dir: runs/sft

train_modules: lora       # authors' config: finetuning_type lora
lora_r: 32                # authors' config: lora_rank 32 (paper: rank 32)
lora_alpha: 64            # LLaMA-Factory default: 2 x rank
lora_dropout: 0.0         # LLaMA-Factory default
# authors' config: lora_target all = every linear layer of the language model (never vision)
lora_target_modules: [q_proj, k_proj, v_proj, o_proj, gate_proj, up_proj, down_proj]

learning_rate: 1.0e-4     # authors' config and paper
lr_scheduler_type: cosine # authors' config
warmup_ratio: 0.1         # authors' config
num_train_epochs: 10      # authors' config (the paper's text says 5)
max_steps: -1             # -1: run num_train_epochs
per_device_train_batch_size: 8   # authors' config
gradient_accumulation_steps: 2   # authors' config (global batch = 8 x 2 x GPUs)
weight_decay: 0.0         # LLaMA-Factory default
max_grad_norm: 1.0        # LLaMA-Factory default
bf16: auto                # authors' config: bf16 true; auto = bf16 where the GPU supports it
gradient_checkpointing: true     # LLaMA-Factory default (saves memory at 65k-pixel images)
seed: 0

image_max_pixels: 65536   # authors' config (the paper trained at 65,536 pixels)
max_length: 0             # 0: no truncation (prompt + description + trajectory fit easily)

logging_steps: 10         # LLaMA-Factory example configs
save_steps: 500           # LLaMA-Factory example configs
save_total_limit: 3
eval_steps: 0             # 0: evaluate at save_steps when eval_file is set
resume_from_checkpoint: ''       # 'last' continues from the newest checkpoint in output_dir
dataloader_num_workers: 2
device: auto
