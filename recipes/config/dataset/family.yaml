# Demonstrations over a generated furniture family (development seeds only: torchrl_test.envs.family),
# with the square table's collection settings; the report range is never in it.
#   python -m recipes.collect dataset=family num_workers=2
#   python -m recipes.train dataset=family run_dir=outputs/train_family
defaults:
  - square_table               # the collection settings (heuristic, task) of the square-table dataset
  - _self_

path: datasets/family
furniture: null                # the pieces are the family's
family:
  first_seed: 0                # envs.family.DEVELOPMENT_SEEDS
  pieces: 100
ranges: {}                     # envs.family.FurnitureRanges overrides
episodes_per_piece: 10         # consecutive episodes on one piece, cycling through them
num_segments: null
num_episodes: 1000             # 10 episodes on each of the 100 pieces
