# @package _global_
# Learns reacher1d on a laptop CPU in a few minutes.
budget:
  name: small
  hl_steps: 150000
  sections: 8
  ppo_chunks: 2
  eval_episodes: 64
ppo:
  num_envs: 128
  num_minibatches: 4
pgpe:
  pop_size: 32
  rollouts: 4
  generations: 4
