# The paper's budget: 1M high-level steps in K = 8 sections, PGPE at 512 x 16 (SPEC §5). A GPU job.
# Whole PPO updates of 1024 envs x 10 steps: 12 a section, so 983,040 high-level steps run (docs/design.md).
name: paper
hl_steps: 1000000
sections: 8
ppo_chunks: 4
pgpe_chunks: 1           # the PGPE generations of a section in one jitted call: seconds on a GPU
eval_episodes: 128
