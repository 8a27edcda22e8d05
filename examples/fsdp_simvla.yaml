# LeRobot 0.6.1 only (FSDP v1). LeRobot main refuses this launch: use --parallelism.dp_shard (docs/distributed.md).
# accelerate config: FSDP (v1, the API lerobot-train 0.6.1's FSDP checkpoint code uses) for SimVLA.
#   accelerate launch --config_file examples/fsdp_simvla.yaml --num_processes=8 $(which lerobot-train) \
#       --policy.type=simvla ...
# Wrap units: the action head's transformer blocks and the VLM's decoder / vision-encoder layers.
# The class names must be present in the model (accelerate raises "Could not find the transformer layer
# class ..." otherwise), so they depend on the backbone:
#   SmolVLM-500M-Instruct (default, model_type idefics3): Block,LlamaDecoderLayer,Idefics3EncoderLayer
#   SmolVLM2 checkpoints (model_type smolvlm):           Block,LlamaDecoderLayer,SmolVLMEncoderLayer
#   Florence-2 (model_type florence2):                    Block,BartEncoderLayer (+ Florence2VisionBlock for DaViT)
# With --policy.conditioning=adaln the head's blocks are AdaLNBlock instead of Block.
# Needs GPUs: on a CPU-only machine accelerate ignores FSDP (lerobot-train passes cpu=True) and runs DDP.
compute_environment: LOCAL_MACHINE
distributed_type: FSDP
num_machines: 1
num_processes: 8
machine_rank: 0
main_training_function: main
mixed_precision: bf16  # used as is with SimVLA's default --policy.dtype=auto; an explicit one overrides it
use_cpu: false
rdzv_backend: static
same_network: true
fsdp_config:
  fsdp_version: 1
  fsdp_sharding_strategy: FULL_SHARD
  fsdp_auto_wrap_policy: TRANSFORMER_BASED_WRAP
  fsdp_transformer_layer_cls_to_wrap: Block,LlamaDecoderLayer,Idefics3EncoderLayer
  fsdp_backward_prefetch: BACKWARD_PRE
  fsdp_forward_prefetch: false
  # Two optimizer param groups (VLM at 0.1 x lr, the rest at lr) inside one FSDP unit need flat params
  # that keep the original parameters.
  fsdp_use_orig_params: true
  fsdp_state_dict_type: FULL_STATE_DICT
  fsdp_offload_params: false
  fsdp_sync_module_states: true
  fsdp_cpu_ram_efficient_loading: false
  fsdp_activation_checkpointing: false
