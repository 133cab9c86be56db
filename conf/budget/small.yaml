# @package _global_
# Learns reacher1d on a laptop CPU in a minute or two per method (docs/results.md has what it gives).
budget:
  name: small
  hl_steps: 300000
  sections: 8
  ppo_chunks: 3          # 15 updates a section: a progress line every 5
  pgpe_chunks: 2         # a progress line every 2 generations
  eval_episodes: 64
ppo:
  num_envs: 256
  num_minibatches: 8
pgpe:
  pop_size: 64
  rollouts: 4
  generations: 4
