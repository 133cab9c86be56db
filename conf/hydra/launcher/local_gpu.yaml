# @package hydra
defaults:
  - submitit_local@launcher
launcher:
  gpus_per_node: 1
  timeout_min: 30
job:
  env_set:
    XLA_PYTHON_CLIENT_MEM_FRACTION: "0.2"
