# The training experiment of every learned method, shared by recipes.train and recipes.reproduce:
# the one copy of its defaults (the sections torchrl_test.methods.train_method reads).
data:
  context_length: 10           # H steps per window (windows stay within an episode)
  batch_size: 32               # windows per batch
  relabel: future              # Algorithm 1's hindsight relabeling: the dataset joined by relabel_copies copies of every
                               #   segment with a goal it achieved (null | future | final | uniform: how the goal is drawn)
  relabel_copies: 1            # D ∪ {tau'}: one relabeled copy per segment
preprocess:
  frame: skill                 # the pick read in the world's frame, the other skills in the hole's (HoleFrame);
                               #   hole: every step in the hole's; world: the cell's own
  modalities: [proprio, vision, tactile]
  standardize_actions: true
  squash: {tip_offset: 0.005}  # field: scale (m), squashed tanh(x / scale) before standardization
  ignore: [tcp_pos, hole_pos, hole_from_tool]  # fields no learned method reads (envs.observations)
loss:
  beta: 0.5                    # beta-NLL weight of the Gaussian policies (0: plain likelihood; LSTM+GMM: plain)
optim:
  lr: 1.0e-3
  warmup_steps: 100
  weight_decay: 0.1
  betas: [0.9, 0.95]
  min_lr_ratio: 0.1
  clip_norm: 1.0
train:
  num_batches: 6000
  compile: auto                # torch.compile the losses: auto (when the run pays back the compile on its device,
                               #   torchrl_test.trainers.offline.resolve_compile: this run stays eager) | true | false
policy:
  target_quantile: 0.9         # R_0 of each skill: this quantile of the returns of the dataset's segments of
                               #   that skill (the reward-to-go restarts at R_0 at every skill switch)
models:                        # each method's network (min_scale: the Gaussian heads' floor, standardized units)
  test: &transformer {embed_dim: 64, num_layers: 2, num_heads: 4, dropout: 0.1, ensemble_size: 5,
                      modality_dropout: 0.1, skill_heads: true, min_scale: 0.1}
  test_wo_relabel: *transformer
  test_wo_tepo: *transformer
  test_wo_stm: *transformer
  filtered_bc: *transformer
  lstm_gmm: {hidden_size: 128, num_layers: 2, num_modes: 5, min_scale: 0.1}
  bc_gsa: {num_clusters: 5, hidden: 128}
