# Hyperparameters of `sb3-deco train --env spread`, per algorithm (RL Zoo's layout). Keys are the algorithm's
# constructor arguments and DecoTeam's n_envs; the sections `team:` (TeamConfig: torch_threads, env_workers ...)
# and `consensus:` (ConsensusConfig: rounds, fit_blocks ...) hold the team's options; `env_kwargs` are the env's.
# Every algorithm uses the tuned preset of examples/train_spread.py (NOTES.md, "Learning on Spread").
default: &tuned
  n_envs: 8
  n_steps: 128
  batch_size: 256
  n_epochs: 4
  learning_rate: 3.0e-4
  critic_learning_rate: 1.0e-3
  gamma: 0.99
  gae_lambda: 0.95
  ent_coef: 0.01
  env_kwargs:
    N: 4
    max_cycles: 30
qdeco: &tuned_deco
  <<: *tuned
  estimator_learning_rate: 0.1
  estimator_epochs: 8
  estimator_kwargs:
    architecture: pooled
  consensus:
    rounds: 40
    fit_blocks: 32
vdeco: *tuned_deco
qdecentral: *tuned_deco
vdecentral: *tuned_deco
qcentral: *tuned
vcentral: *tuned
qcentral_peragent: *tuned
qindependent: *tuned
vindependent: *tuned
