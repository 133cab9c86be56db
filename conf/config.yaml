# evoctl train: EvoControl and its baselines (SPEC §1). Every value is typed by evoctl.config's schemas.
defaults:
  - train_schema
  - env: reacher1d
  - lowlevel: mlp
  - ppo: default
  - pgpe: default
  - anneal: linear
  - budget: paper
  - override hydra/job_logging: evoctl  # Hydra's default, train.log opened at its first line
  - _self_

seed: 0
# resume: a run directory; continues from its latest complete checkpoint with the config saved there.
# resume=auto: continue the run in this job's own directory (hydra.run.dir, or the sweep's subdir) if it holds
# a checkpoint of the same config, skip it if it is complete, else start it: for requeued or relaunched sweeps
# (a single run's default hydra.run.dir is new each time, so there it is a fresh run, and says so).
resume: null
# devices: how many local accelerators split the PPO env batch and the PGPE population (one 1-D mesh; see
# docs/scaling.md); null: all of them. ppo.num_envs and pgpe.pop_size must be divisible by the count.
devices: null

hydra:
  # .hydra/ (the composed config, Hydra's and the overrides) is written by evoctl once the job holds its
  # directory (cli._save_hydra_files): Hydra writes it before the job starts, over a running job's.
  output_subdir: null
  run:
    dir: runs/${env.name}-${lowlevel.name}-seed${seed}-${now:%Y%m%d-%H%M%S}
  sweep:
    dir: multirun/${now:%Y-%m-%d_%H-%M-%S}
    # One directory per job: its env, low level and seed, then its other overrides, if any
    # (reacher1d-mlp-seed0+pgpe.generations=2): jobs of a sweep over any key get directories of their own.
    subdir: ${env.name}-${lowlevel.name}-seed${seed}${evoctl_overrides:${hydra.job.override_dirname}}
  job:
    name: train
    chdir: false
    config:
      override_dirname:
        exclude_keys: [env, lowlevel, seed, resume, devices]
        item_sep: "+"
