# Policy checkpoints against the heuristic on the same fixed initial states: Table 1's layout.
#   python -m recipes.evaluate                                      # recipes.train's policy
#   python -m recipes.evaluate 'policies=[results/reproduce/checkpoints/test_seed0.pt,outputs/train/policy.pt]'
#   python -m recipes.evaluate furniture=[stool] episodes=20 vision_noise_cm=0.5
#   python -m recipes.evaluate 'policies=[[a.pt,b.pt,c.pt]]'        # several seeds deployed as one ensemble
#   python -m recipes.evaluate furniture_module=my_pieces furniture=[my_leg]   # a piece my_pieces.py registers
defaults:
  - dataset: square_table    # the heuristic row runs the pace of this dataset's demonstrator
  - _self_

policies: [outputs/train/policy.pt]   # torchrl_test.methods.load_policy files: one row each
furniture_module: null                # a module (or list) imported first: the pieces it registers can be named below
furniture: [square_table, stool]      # the stool is zero-shot for a policy trained on square-table data
episodes: 50                          # fixed initial states per furniture
max_steps: null                       # episode cap (null: the env's own, which follows the piece)
state_seed: 1234                      # the reproduction's (recipes/config/reproduce.yaml eval.state_seed)
env_seed: 0                           # sensor noise
vision_noise_cm: 0.0                  # pose-estimate noise of the robustness table (0.1, 0.2, 0.5, 1.0)
out_dir: outputs/evaluate             # table.md, table.csv, eval/*.json
threads: 1                            # torch threads (the simulation steps on one core)
progress: true

hydra:
  run:
    dir: ${out_dir}/hydra
  output_subdir: null
  job:
    chdir: false
