# examples/tune_spread.py: best of 12 finished trials, score -32.663
qcentral:
  n_envs: 8
  n_steps: 128
  batch_size: 256
  n_epochs: 10
  learning_rate: 0.0024857083326409084
  critic_learning_rate: 0.0012429810235032865
  gamma: 0.99
  gae_lambda: 0.99
  ent_coef: 1.0544974336376072e-05
  env_kwargs:
    N: 4
    max_cycles: 30
