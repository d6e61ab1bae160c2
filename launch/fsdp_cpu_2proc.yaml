# FSDP2 on one CPU machine, 2 processes (gloo): the CI check of the FSDP path (tests/training/test_scale.py).
# accelerate itself turns FSDP on a CPU into plain DDP (its FSDP switch only fires on an accelerator device),
# so dit_policy.training.loop.make_accelerator re-applies it (see docs/ARCHITECTURE.md, "Scale-out").
compute_environment: LOCAL_MACHINE
distributed_type: FSDP
num_machines: 1
num_processes: 2
machine_rank: 0
main_process_ip: 127.0.0.1
main_process_port: 29513
mixed_precision: "no"
use_cpu: true
rdzv_backend: static
same_network: true
fsdp_config:
  fsdp_version: 2
  fsdp_auto_wrap_policy: TRANSFORMER_BASED_WRAP
  fsdp_transformer_layer_cls_to_wrap: DiTBlock
  fsdp_state_dict_type: SHARDED_STATE_DICT
  fsdp_cpu_ram_efficient_loading: false
  fsdp_offload_params: false
  fsdp_reshard_after_forward: true
