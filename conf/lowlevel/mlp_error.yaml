# EvoControl: MLP(q_target - q, qdot) (SPEC §4)
name: mlp_error
