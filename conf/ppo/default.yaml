# High-level PPO: the paper's hyper-parameters (SPEC §5), PureJaxRL's for Brax but for num_envs and
# num_minibatches (PureJaxRL's example: 2048 and 32).
learning_rate: 3.0e-4
num_envs: 1024
num_steps: 10          # high-level steps per rollout
update_epochs: 4
num_minibatches: 8
gamma: 0.99
gae_lambda: 0.95
clip_eps: 0.2
ent_coef: 0.0
vf_coef: 0.5
max_grad_norm: 0.5
anneal_lr: false         # true: lr falls linearly to 0 over the run, one step per update (PureJaxRL)
hidden_sizes: [256, 256]  # [ours]: PureJaxRL's continuous-control actor-critic
normalize_obs: true       # running mean/std of the high-level observation
normalize_reward: true    # rewards / running std of the discounted return (PureJaxRL NORMALIZE_ENV)
start_pool: true          # [ours] auto-resets take fresh starts from a pool drawn in one batch when needed
substep_unroll: 1         # [ours] the rollouts' 16-substep scan unrolled by this (4: +15% PPO phase, H200, +9 s compile)
lean_carry: true          # [ours] the rollouts' substep scan carries only the MJX leaves a step reads (+16%, H200)
