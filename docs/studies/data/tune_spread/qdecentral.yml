# examples/tune_spread.py: best of 12 finished trials, score -31.961
qdecentral:
  n_envs: 8
  n_steps: 128
  batch_size: 256
  n_epochs: 2
  learning_rate: 0.00010789816816471728
  critic_learning_rate: 0.0027583475549166764
  gamma: 0.99
  gae_lambda: 0.99
  ent_coef: 0.00018976615757974562
  estimator_learning_rate: 0.1
  estimator_epochs: 8
  estimator_kwargs:
    architecture: pooled
  consensus_kwargs:
    rounds: 72
    fit_blocks: 32
  env_kwargs:
    N: 4
    max_cycles: 30
