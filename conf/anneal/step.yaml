# alpha schedule, see evoctl.config.AnnealConfig (SPEC §5).
schedule: step
steps: 4     # plateaus of the staircase
