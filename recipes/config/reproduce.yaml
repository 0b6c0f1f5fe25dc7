# The paper's tables and figures in simulation: every method trained on the same dataset, evaluated
# on the square table (in distribution) and the stool (zero-shot), plus TEST's vision-noise sweep.
#   python -m recipes.reproduce                                   # the full run (hours on 2 cores)
#   python -m recipes.reproduce train.num_batches=1000 eval.episodes=20     # scaled down
#   python -m recipes.reproduce report_only=true                  # rebuild tables from eval/*.json
# Rerunning the same command after an interrupt resumes: every finished checkpoint, evaluation,
# figure and video is kept; the tables are rebuilt from the evaluation files. A results folder holds
# one dataset/train/models configuration (another one is refused: its checkpoints are not reused).
results_dir: results/reproduce
report_only: false
dataset:
  path: datasets/square_table    # reused if it holds this collection, else collected, resumed or extended; another is refused
  num_segments: 16000            # 8x the paper's 2,000 segments (the stool needs them: docs/results.rst, v23)
  num_episodes: null
  seed: 0
  num_workers: 1
  heuristic:                     # HeuristicConfig overrides: corrective approach and recovery data (docs/heuristics.rst)
    approach_noise: 0.006
    approach_angle_noise: 0.052    # 0.12 with grasp_tilt 0.12 (results/reproduce_v13) lost square-table reaches
    perturb_prob: 0.3              # DART: kicked executions, the planned actions as labels
    perturb_noise: 0.006
    perturb_angle_noise: 0.05
    perturb_label: planned
    reach_miss_prob: 0.3           # descents beside the hole and the way back (docs/heuristics.rst, "Missed descents")
    max_turn: 1.3089969            # 75-degree screw turns, not 30: half the screw steps (docs/heuristics.rst, "Its pace")
  task: {}                       # TaskConfig overrides for the collection, e.g. '+dataset.task.top_y=[-0.16,-0.06]'
                                 # (the evaluation keeps the defaults; a wider placement: docs/results.rst)
methods: [bc_gsa, lstm_gmm, test_wo_stm, test_wo_tepo, test, heuristic]
furniture: [square_table, stool]  # the stool is never in the training data (zero-shot)
seeds: [0, 1, 2]                  # training seeds (the heuristic: policy seeds)
ensembles: [test]                 # also deployed as one policy over all seeds (evaluation.methods.ActorEnsemble):
                                  #   Table 1's row 'TEST (Ours), ensemble of seeds 0, 1, 2'; none with one seed
train:
  num_batches: 6000
  batch_size: 32
  context_length: 10
  lr: 1.0e-3
  warmup_steps: 100
  target_quantile: 0.9            # target return R_0: this quantile of the dataset's episode returns
  beta: 0.5                       # beta-NLL weight of the Gaussian policies (0: plain likelihood)
  ignore: [tcp_pos, hole_pos, hole_from_tool]  # observation fields no learned method reads (evaluation.methods.OBSERVATION_FIELDS)
  squash: {tip_offset: 0.005}     # field: scale (m), squashed tanh(x / scale) before standardization; or field: {scale, mode: radial}
  frame: skill                    # the pick read in the world's frame, the other skills in the hole's (torchrl_test.transforms.to_hole_frame;
                                  #   methods without skills: the hole's at every step); or hole (every step, v24 and before); or world
  standardize_actions: true       # actions standardized per dimension (evaluation.methods.action_stats)
  ema_decay: null                 # checkpoints hold a moving average of the weights with this decay (trainers.WeightAveragingHook); null: the last weights
  history_dropout: 0.0            # share of training windows whose history is cut to a random length (trainers.ContextWindows)
models:
  # min_scale: the Gaussian heads' scale floor, in standardized action units (docs/results.rst, v24)
  test: {embed_dim: 64, num_layers: 2, num_heads: 4, min_scale: 0.1}
  test_wo_tepo: {embed_dim: 64, num_layers: 2, num_heads: 4, min_scale: 0.1}
  test_wo_stm: {embed_dim: 64, num_layers: 2, num_heads: 4, min_scale: 0.1}
  lstm_gmm: {hidden_size: 128, num_layers: 2, num_modes: 5, min_scale: 0.1}  # in standardized action units (docs/results.rst, v23)
  bc_gsa: {num_clusters: 5, hidden: 128}
eval:
  episodes: 50                    # fixed initial states per furniture, shared by every method and seed
  state_seed: 1234
  env_seed: 0
noise:
  method: test
  levels_cm: [0.1, 0.2, 0.5, 1.0]
figures:
  tsne_episodes: 4                # TEST episodes per furniture embedded in the t-SNE
  videos: true
threads: 1                        # torch threads (leave the other cores to the simulation)
progress: true

hydra:
  run:
    dir: ${results_dir}/hydra
  output_subdir: null
  job:
    chdir: false
