# alpha schedule, see evoctl.config.AnnealConfig (SPEC §5).
schedule: step
steps: 4     # plateaus of the staircase
end: 1.0    # the training progress at which alpha reaches 0 (0.875 = (K-1)/K: the last PPO phase at alpha 0)
