# @package _global_
# A complete run in well under a minute on a CPU, for tests: every phase runs, nothing is learned. A section
# (32 high-level steps) is shorter than an episode (63), so on a task without termination (reacher1d) no
# episode ends in the first section's PPO: its return reads n/a, and curves.png has one PPO point.
budget:
  name: smoke
  hl_steps: 1024
  sections: 2
  ppo_chunks: 1
  pgpe_chunks: 1
  eval_episodes: 4
ppo:
  num_envs: 16
  num_steps: 8
  num_minibatches: 2
  update_epochs: 2
  hidden_sizes: [32, 32]
pgpe:
  pop_size: 4
  rollouts: 2
  generations: 2
