# Q-Deco's searched settings (tune_spread/qdeco.yml, examples/tune_spread.py: best of 12 finished trials, score -32.251) with the critic on the own observation
qdeco:
  n_envs: 8
  n_steps: 128
  batch_size: 256
  n_epochs: 8
  learning_rate: 0.00023141589819278329
  critic_learning_rate: 0.0026079282886399607
  gamma: 0.99
  gae_lambda: 1.0
  critic_input: obs
  ent_coef: 5.8423179693322064e-05
  estimator_learning_rate: 0.029082975915641147
  estimator_epochs: 1
  estimator_kwargs:
    architecture: pooled
  consensus_kwargs:
    rounds: 65
    fit_blocks: 32
  env_kwargs:
    N: 4
    max_cycles: 30
