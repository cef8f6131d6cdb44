# examples/tune_spread.py: best of 12 finished trials, score -32.061
vindependent:
  n_envs: 8
  n_steps: 128
  batch_size: 256
  n_epochs: 4
  learning_rate: 0.000801343801184236
  critic_learning_rate: 0.00019818199436078844
  gamma: 0.99
  gae_lambda: 0.99
  ent_coef: 0.0025791936883666077
  env_kwargs:
    N: 4
    max_cycles: 30
