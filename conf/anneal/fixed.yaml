# alpha schedule, see evoctl.config.AnnealConfig (SPEC §5).
schedule: fixed
value: 0.5   # the constant alpha
