# Low-level PGPE through evojax's implementation (paper, SPEC §5).
pop_size: 512
rollouts: 16            # episodes per individual; fitness = their mean return
center_lr: 0.05
stdev_lr: 0.1
init_stdev: 0.1
generations: 8          # per section
optimizer: adam
