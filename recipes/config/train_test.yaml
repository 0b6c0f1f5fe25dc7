# Offline training of TEST (STM + TEPO heads on the tactile skill transformer).
#   python -m recipes.train_test                                  # synthetic data, defaults
#   python -m recipes.train_test dataset=/path/to/dataset train.num_batches=20000
#   python -m recipes.train_test resume=true                      # continue from checkpoint.path
#   python -m recipes.train_test model.modalities=[proprio,vision]   # the w/o-TEPO ablation
#   torchrun --nproc_per_node=2 -m recipes.train_test             # DDP: 2 ranks, batch_size per rank
# The run ends with ${policy.path}, a policy checkpoint for torchrl_test.evaluation.load_policy.
# The reproduction's TEST (recipes/config/reproduce.yaml) is data.batch_size=32 model.embed_dim=64
# model.num_layers=2 optim.lr=1e-3 optim.warmup_steps=100 train.num_batches=6000.
seed: 0
device: auto                 # auto | cpu | cuda
dataset: synthetic           # a dataset directory (torchrl_test.data.load_dataset) or "synthetic"
synthetic:
  num_episodes: 64
run_dir: outputs/train_test  # logs and checkpoints go here

data:
  context_length: 10         # H steps per window
  batch_size: 64             # windows per batch
  traj_key: episode          # windows stay within an episode ("segment": within one skill)
  relabel: null              # hindsight relabeling of every sampled window: null | future | final | uniform
                             #   (needs traj_key=segment: one relabeled goal per skill segment)
  relabel_ratio: 0.8         # fraction of the windows relabeled

preprocess:                  # as the reproduction's train.* entries (evaluation.methods.preprocess_steps)
  frame: skill               # the pick read in the world's frame, the other skills in the hole's; or hole (every step); or world
  standardize_actions: true  # actions standardized per dimension
  squash: {tip_offset: 0.005}                 # field: scale (m), squashed tanh(x / scale) before standardization
  ignore: [tcp_pos, hole_pos, hole_from_tool]  # observation fields the model never reads (evaluation.methods.OBSERVATION_FIELDS)

model:
  modalities: [proprio, vision, tactile]   # one token each per step, in this order
  embed_dim: 128
  num_layers: 3
  num_heads: 4
  dropout: 0.1
  max_timestep: 1024
  rtg_scale: 0.01
  modality_dropout: 0.1      # train-time probability of masking a modality for a window
  drop_modalities: []        # always masked (e.g. a failed sensor)
  ensemble_size: 5           # K TEPO heads
  covariance: diag           # diag | full
  min_scale: 0.1             # floor of every TEPO scale, in standardized action units (docs/results.rst, v24)
  skill_heads: true          # each skill its own TEPO output layers
  distribution: normal       # normal | tanh_normal (diag only)

loss:
  mode: joint                # joint | alternating (Algorithm 1: an STM then a TEPO step per batch)
  stm_coef: 1.0
  lambda_init: 0.01          # entropy weight lambda
  learn_lambda: false
  target_entropy: auto       # auto = -action_dim
  beta: 0.5                  # beta-NLL: per-dimension likelihood weighted by the detached variance^beta
  label_smoothing: 0.0
  functional: true

optim:
  lr: 3.0e-4
  weight_decay: 0.1
  betas: [0.9, 0.95]
  warmup_steps: 200
  min_lr_ratio: 0.1
  clip_norm: 1.0

train:
  num_batches: 2000
  progress_bar: true
  compile: false             # torch.compile the transformer backbone

logger:
  backend: csv               # csv | tensorboard | wandb | none
  log_dir: ${run_dir}/logs
  exp_name: train_test
  log_interval: 10           # batches

policy:                      # what the run ends with: the deployable policy
  path: ${run_dir}/policy.pt
  target_quantile: 0.9       # target return R_0: this quantile of the dataset's episode returns

checkpoint:                  # the trainer's state, for resume=true
  path: ${run_dir}/checkpoint.pt
  interval: 500              # batches (0: only at the end)
resume: false

distributed:
  backend: auto              # under torchrun: auto (nccl on GPU, gloo on CPU) | gloo | nccl

eval:                        # rollouts of the policy being trained, logged under eval/ (rank 0)
  interval: 0                # batches between evaluations (0: none)
  furniture: square_table    # square_table | stool
  episodes: 5                # the same seeded initial states at every evaluation

hydra:
  run:
    dir: ${run_dir}/hydra
  job:
    chdir: false
