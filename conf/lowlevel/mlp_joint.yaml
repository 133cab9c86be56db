# EvoControl: MLP(hl_action, q, qdot) (SPEC §4)
name: mlp_joint
