# Ship a reproduction's policy with the package: python -m recipes.pretrained [overrides]
#   python -m recipes.pretrained      # TEST seed 0 of results/reproduce -> torchrl_test/methods/pretrained/test.{pt,json}
# Run it after python -m recipes.reproduce (the checkpoint, its dataset and its evaluations come from
# there); load the result with torchrl_test.methods.load_policy("pretrained:test").
defaults:
  - dataset: square_table     # the dataset the checkpoint was trained on (its manifest is recorded)
  - override hydra/job_logging: disabled
  - _self_

name: test                    # the shipped name: load_policy("pretrained:<name>")
method: test
seed: 0                       # the first training seed of the reproduction
results_dir: results/reproduce
max_megabytes: 10             # a checkpoint larger than this is refused (it ships in the wheel)
overwrite: false              # replace a shipped policy of that name whose bytes differ
furniture_module: null        # a module (or list) imported first (the pieces it registers)

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
