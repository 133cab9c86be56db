# EvoControl: MLP(hl_action, q, qdot) (SPEC §4)
name: mlp_joint
hidden_sizes: null     # the MLP's hidden layers; null: [64, 64] [ours]
out_init_scale: null   # its output layer's orthogonal init scale; null: 0.01 (starts near zero torque) [ours]
