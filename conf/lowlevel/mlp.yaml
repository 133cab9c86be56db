# EvoControl: alpha*PD + (1-alpha)*MLP(hl_action, obs) (SPEC §4)
name: mlp
hidden_sizes: null     # the MLP's hidden layers; null: [64, 64] [ours]
out_init_scale: null   # its output layer's orthogonal init scale; null: 0.01 (starts near zero torque) [ours]
