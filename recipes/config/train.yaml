# Train one method offline on the dataset: python -m recipes.train [overrides]
#   python -m recipes.train                                  # TEST on the reproduction's dataset and settings
#   python -m recipes.train method=lstm_gmm seed=1
#   python -m recipes.train dataset=synthetic train.num_batches=200   # no simulator: a quick check
#   python -m recipes.train                                  # rerun: resumes from ${run_dir}/checkpoint.pt,
#                                                            # does nothing if that run finished
#   python -m recipes.train seed=1 overwrite=true            # replace the run of another configuration there
#   torchrun --nproc_per_node=2 -m recipes.train             # DDP: 2 ranks, data.batch_size per rank
# The run ends with ${run_dir}/policy.pt, a policy checkpoint for torchrl_test.methods.load_policy.
defaults:
  - dataset: square_table
  - training
  - _self_

method: test                 # one of torchrl_test.methods.METHODS (learned)
seed: 0
furniture_module: null       # a module (or list) imported first: the pieces it registers can be named in eval.furniture
device: auto                 # auto | cpu | cuda
run_dir: outputs/train       # policy.pt, checkpoint.pt and logs go here
progress: true
logger:
  backend: csv               # csv | tensorboard | wandb | none
  log_interval: 10           # batches
checkpoint_interval: 500     # batches between trainer checkpoints (0: only at the end)
overwrite: false             # true: delete the run of another configuration in run_dir (its policy, checkpoint, logs) and train
eval:                        # rollouts of the policy being trained, logged under eval/ (rank 0)
  interval: 0                # batches between evaluations (0: none)
  furniture: square_table
  episodes: 5                # the same seeded initial states at every evaluation
distributed:
  backend: auto              # under torchrun: auto (nccl on GPU, gloo on CPU) | gloo | nccl

hydra:
  run:
    dir: ${run_dir}/hydra
  output_subdir: null
  job:
    chdir: false
