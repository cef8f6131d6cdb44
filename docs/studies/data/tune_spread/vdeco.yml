# examples/tune_spread.py: best of 12 finished trials, score -32.412
vdeco:
  n_envs: 8
  n_steps: 128
  batch_size: 256
  n_epochs: 1
  learning_rate: 0.0001202298316641993
  critic_learning_rate: 0.00011268145953419515
  gamma: 0.99
  gae_lambda: 0.92
  ent_coef: 0.0019528313078509085
  estimator_learning_rate: 0.08818005933797221
  estimator_epochs: 14
  estimator_kwargs:
    architecture: pooled
  consensus_kwargs:
    rounds: 61
    fit_blocks: 32
  env_kwargs:
    N: 4
    max_cycles: 30
