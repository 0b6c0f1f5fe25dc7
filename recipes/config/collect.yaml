# Collect heuristic demonstrations into an offline dataset (TensorDictReplayBuffer over memmap).
#   python -m recipes.collect                                          # the reproduction's 16,000 segments
#   python -m recipes.collect dataset.num_segments=2000                # a quicker, smaller dataset
#   python -m recipes.collect num_workers=2
#   python -m recipes.collect dataset.furniture=stool dataset.path=datasets/stool dataset.num_segments=200
#   python -m recipes.collect backend=ray num_workers=8 ray.address=auto   # on a Ray cluster
#   python -m recipes.collect furniture_module=my_pieces dataset.furniture=my_leg dataset.path=datasets/my_leg
# Rerunning the same command after an interrupt (even kill -9) resumes the collection; a finished
# dataset is reopened, or extended when only num_segments (num_episodes) grew; another configuration
# in an existing directory needs overwrite=true.
defaults:
  - dataset: square_table
  - _self_

furniture_module: null       # a module (or list) imported first: the pieces it registers (register_furniture) can be
                             #   collected by name, e.g. furniture_module=my_pieces dataset.furniture=my_leg
num_workers: 1               # worker processes (episodes are seeded by index: any count gives the same data)
backend: local               # local (worker processes) | ray (TorchRL RayCollector actors; pip install 'torchrl_test[ray]')
ray:
  address: null              # null: start a local Ray cluster for the run; "auto" / "ray://head:10001": join one
  init: {}                   # more ray.init keyword arguments, e.g. {runtime_env: {working_dir: .}}
flush_every: 8               # episodes per atomic commit
overwrite: false
progress: true
summary: true                # print the dataset summary at the end

hydra:
  run:
    dir: outputs/collect/hydra
  output_subdir: null
  job:
    chdir: false
