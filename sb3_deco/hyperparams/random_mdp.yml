# Hyperparameters of `sb3-deco train --env random_mdp` (paper Sec. 5.1's networked MDP, with the library's neural
# networks; examples/linear_random_mdp.py runs the paper's linear setting). Episodes are truncated at 100 steps so
# that evaluation ends.
default: &base
  n_envs: 4
  n_steps: 128
  batch_size: 256
  n_epochs: 4
  env_kwargs:
    max_steps: 100
qdeco: *base
vdeco: *base
qcentral: *base
vcentral: *base
qcentral_peragent: *base
qdecentral: *base
vdecentral: *base
qindependent: *base
vindependent: *base
