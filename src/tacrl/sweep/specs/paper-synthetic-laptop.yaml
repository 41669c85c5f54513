# A laptop-sized version of paper-synthetic.yaml (read its comments for where each value comes
# from): the same methods and draws on the smaller settings (2k-8k steps, 2-8 tasks of 2-8
# dims: 3 x 3 x 3 x 2 = 54 cells), without the widest hidden size (128) and buffer (1e6).
name: paper-synthetic-laptop
description: "paper-synthetic reduced to run on a laptop: 2k-8k steps, 2-8 tasks, 2-8 dims, hidden sizes up to 64, buffers up to 1e5"

fixed:
  benchmark.name: quadratic              # paper: the Quadratic Optimization benchmark
  benchmark.episode_length: 100          # paper: episode length 100
  sac.tau: 0.005                         # paper: tau 5e-3, all methods
  # paper: context size 30 for the methods with a context (task ID, RNN, TX). Applied after
  # the search (a fixed entry with `when`), so that it reads the drawn method's encoder.
  model.context_size: {value: 30, when: {model.encoder: [taskid, rnn, tx]}}
  eval.episodes: 2                       # ours: 2 deterministic episodes per task and evaluation
  # paper: 2-layer ReLU MLPs (model.hidden_sizes below) and 1-layer GRUs are tacrl's only
  # architectures; model.tx_dropout is not in the paper and keeps tacrl's default.

grid:                                    # ours: the paper's smallest settings
  total_steps: [2000, 4000, 8000]
  benchmark.num_tasks: [2, 4, 8]
  benchmark.dims: [2, 4, 8]
  meta.regime: [cl, mtl]                 # paper: continual (CL) or multi-task (MTL) training

search:
  method:                                # paper: the methods of each regime, uniformly
    - choice: [er, er-taskid, er-mh, er-tamh, er-tx, 3rl, 3rl-mh, finetuning, finetuning-mh]
      when: {meta.regime: cl}
    - choice: [mtl, mtl-taskid, mtl-mh, mtl-rnn, mtl-tx]
      when: {meta.regime: mtl}
  sac.auto_entropy: {choice: [true, false]}          # paper: automatic entropy tuning on/off
  sac.lr: {log_uniform: [1.0e-5, 0.1]}               # paper: learning rate, log-uniform
  sac.batch_size: {int_uniform: [2, 256]}            # paper: batch size, uniform integer
  sac.warmup_steps: {int_uniform: [2, 100]}          # paper: warm-up (random actions)
  sac.burnin_steps: {int_uniform: [2, 100]}          # paper: burn-in (no updates before)
  model.hidden_sizes:                                # paper, without 128
    choice: [[8, 8], [16, 16], [32, 32], [64, 64]]
  # paper: ER methods only; FineTuning and MTL keep tacrl's default buffer (100,000).
  strategy.replay_cap: {choice: [1.0, 0.8, 0.5], when: {strategy.name: er}}
  strategy.buffer_size: {choice: [1000, 10000, 100000], when: {strategy.name: er}}  # no 1e6
  model.history_length: {choice: [2, 4, 8, 16], when: {model.encoder: [rnn, tx]}}  # paper
  model.tx_hidden_size: {choice: [8, 16], when: {model.encoder: tx}}               # paper
  model.tx_heads: {choice: [1, 2], when: {model.encoder: tx}}                      # paper
  model.tx_positional: {choice: [learned, sinusoidal], when: {model.encoder: tx}}  # paper
  model.tx_token_embedding: {choice: [learned, none], when: {model.encoder: tx}}   # paper
  # ours: 10 evaluations per run, a checkpoint every quarter, diagnostics 20 times per run.
  eval.every: {fraction_of: total_steps, fraction: 0.1, min: 1}
  checkpoint_every: {fraction_of: total_steps, fraction: 0.25, min: 100}
  diagnostics_every: {fraction_of: total_steps, fraction: 0.05, min: 1}
