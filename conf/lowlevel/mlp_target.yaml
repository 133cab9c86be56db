# EvoControl: MLP(hl_action) (SPEC §4)
name: mlp_target
