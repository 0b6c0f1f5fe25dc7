# Zero-shot over a generated furniture family: a policy trained on one piece (the square table, as
# the paper trains) and the demonstrators on pieces nobody tuned for (torchrl_test.envs.family).
#   python -m recipes.zero_shot                                   # the shipped TEST, 20 pieces x 10 episodes
#   python -m recipes.zero_shot policy=outputs/train/policy.pt pieces=50 episodes=5
#   python -m recipes.zero_shot 'policy=[a.pt,b.pt,c.pt]'        # several seeds deployed as one ensemble
#   python -m recipes.zero_shot policy=null first_seed=0          # the demonstrators alone, on development pieces
#   python -m recipes.zero_shot '~demonstrators'                  # the policy alone (no AR: its reference is the collector)
# Rerunning skips every (policy, piece) evaluation already written for the same source and states.
defaults:
  - dataset: square_table      # the collector row runs this dataset's demonstrator
  - _self_

policy: pretrained:test        # a load_policy source (file, pretrained:<name>, or a list: an ensemble); null: none
label: TEST                    # the learned row's name in the tables
pieces: 20                     # generated pieces, seeds first_seed, first_seed + 1, ...
first_seed: 10000              # envs.family.REPORT_SEEDS.start (development seeds: 0-9,999)
ranges: {}                     # envs.family.FurnitureRanges overrides, e.g. '+ranges.round_leg_prob=1.0'
episodes: 10                   # initial states per piece
state_seed: 1234               # initial states (drawn per piece from this seed)
env_seed: 0                    # sensor noise
demonstrators:                 # heuristic rows: name -> HeuristicConfig overrides on top of the dataset's
  collector: {}                #   the dataset's demonstrator with all its randomness (AR's reference)
  scripted:                    #   nominal pace, randomizations off: the sanity-check script
    pace_range: [1.0, 1.0]
    target_noise: 0.0
    angle_noise: 0.0
    insert_noise_prob: 0.0
    align_noise: 0.0
    detour_prob: 0.0
    pause_prob: 0.0
    partial_prob: 0.0
    adjust_twist_spread: 0.0
    approach_noise: 0.0
    approach_angle_noise: 0.0
    perturb_prob: 0.0
    reach_miss_prob: 0.0
out_dir: outputs/zero_shot     # pieces.md, pieces.csv, summary.md, summary.json, zero_shot.png, eval/*.json
threads: 1
progress: true

hydra:
  run:
    dir: ${out_dir}/hydra
  output_subdir: null
  job:
    chdir: false
