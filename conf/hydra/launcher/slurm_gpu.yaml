# @package hydra
# Sweeps on a Slurm cluster through submitit: one job array, a job per override combination, one GPU each.
#   evoctl train -m hydra/launcher=slurm_gpu hydra.launcher.partition=gpu env=ant seed=0,1,2,3,4
# Submit from a login node with evoctl installed in a virtualenv the compute nodes see (same path).
defaults:
  - submitit_slurm@launcher
launcher:
  partition: null           # sbatch --partition; null: the cluster's default (hydra.launcher.partition=gpu)
  # sbatch --time, minutes; a job past it is killed. resume=<its run dir> goes on; or relaunch the sweep
  # with resume=auto and the same hydra.sweep.dir: finished jobs are skipped, killed ones continue.
  timeout_min: 240
  gpus_per_node: 1          # GPUs of a job; with devices=null evoctl shards over all of them
  tasks_per_node: 1         # processes a node; one per GPU with nodes > 1 makes a multi-process JAX job
  nodes: 1
  cpus_per_task: 8
  mem_gb: 32                # host memory of a job
  array_parallelism: 64     # jobs of the array running at once
  # setup: ["module load cuda/12.4"]   # shell lines the job runs before srun
  # additional_parameters: {account: myproject, qos: normal}
job:
  env_set:
    # A GPU of its own: no need to share, but allocate as needed (a Slurm "shard" or MPS GPU is shared).
    XLA_PYTHON_CLIENT_PREALLOCATE: "false"
    XLA_PYTHON_CLIENT_MEM_FRACTION: "0.9"
callbacks:
  distributed:
    # jax.distributed.initialize() in each task's process when the job step has several (tasks_per_node or
    # nodes > 1), before evoctl starts JAX: docs/scaling.md, "Several hosts".
    _target_: evoctl.sharding.DistributedCallback
