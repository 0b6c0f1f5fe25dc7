# Collect heuristic demonstrations into an offline dataset (TensorDictReplayBuffer over memmap).
#   python -m recipes.collect                                   # 2,000 square-table segments
#   python -m recipes.collect num_workers=2 path=datasets/square_table
#   python -m recipes.collect furniture=stool path=datasets/stool num_segments=200   # held-out furniture
#   python -m recipes.collect num_segments=null num_episodes=10 path=/tmp/tiny
#   python -m recipes.collect backend=ray num_workers=8 ray.address=auto   # on a Ray cluster
# Rerunning the same command after an interrupt (even kill -9) resumes the collection; a finished
# dataset is reopened, or extended when only num_segments (num_episodes) grew; another configuration
# in an existing directory needs overwrite=true.
path: datasets/${furniture}  # dataset directory
furniture: square_table      # the stool is never in the default training data (zero-shot)
num_segments: 2000           # the paper's 2,000 skill-segment trajectories
num_episodes: null           # or: a number of episodes (set num_segments=null)
seed: 0
num_workers: 1               # worker processes (episodes are seeded by index: any count gives the same data)
backend: local               # local (worker processes) | ray (TorchRL RayCollector actors; pip install 'torchrl_test[ray]')
ray:
  address: null              # null: start a local Ray cluster for the run; "auto" / "ray://head:10001": join one
  init: {}                   # more ray.init keyword arguments, e.g. {runtime_env: {working_dir: .}}
flush_every: 8               # episodes per atomic commit
overwrite: false
progress: true
summary: true                # print the dataset summary at the end
max_steps: null              # episode cap (null: the task's 80 policy steps)
vision_noise: null           # camera noise override, metres (null: the cell's default)
heuristic: {}                # HeuristicConfig overrides, e.g. +heuristic.max_step=0.02
task: {}                     # TaskConfig overrides, e.g. '+task.top_y=[-0.16,-0.06]' (initial-state ranges)

hydra:
  run:
    dir: outputs/collect/hydra
  output_subdir: null
  job:
    chdir: false
