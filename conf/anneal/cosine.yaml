# alpha schedule, see evoctl.config.AnnealConfig (SPEC §5).
schedule: cosine
