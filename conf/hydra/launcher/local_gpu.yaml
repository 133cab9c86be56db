# @package hydra
# Sweeps on this machine through submitit's local executor: each job its own process, all started at once.
#   evoctl train -m hydra/launcher=local_gpu seed=0,1,2,3 budget=small
# submitit gives every job the first `gpus_per_node` GPUs (CUDA_VISIBLE_DEVICES=0,...): the jobs share them.
# (The plugin's own submitit_local sets gpus_per_node to none, which hides every GPU: its jobs run on CPU.)
# JAX would preallocate 75% of a GPU in each process; here a job allocates as it needs, up to
# XLA_PYTHON_CLIENT_MEM_FRACTION of each GPU: 0.2 fits 4 jobs per GPU. For N jobs on a GPU, about 0.9 / N:
#   hydra.job.env_set.XLA_PYTHON_CLIENT_MEM_FRACTION=0.45
defaults:
  - submitit_local@launcher
launcher:
  timeout_min: 240          # each job is stopped after this long, minutes
  gpus_per_node: 1          # GPUs each job sees; with devices=null a job shards over all of them
  tasks_per_node: 1
  nodes: 1
job:
  env_set:
    XLA_PYTHON_CLIENT_PREALLOCATE: "false"
    XLA_PYTHON_CLIENT_MEM_FRACTION: "0.2"
