# The paper's tables and figures in simulation: every method trained on the same dataset, evaluated
# on the square table (in distribution) and the stool (zero-shot), plus TEST's vision-noise sweep.
#   python -m recipes.reproduce                                   # the full run (hours on 2 cores)
#   python -m recipes.reproduce train.num_batches=1000 eval.episodes=20 results_dir=results/small
#   python -m recipes.reproduce report_only=true                  # rebuild tables from eval/*.json
# Rerunning the same command after an interrupt resumes: every finished checkpoint, evaluation,
# figure and video is kept, an unfinished training continues from its trainer checkpoint; the
# tables are rebuilt from the evaluation files. A results folder holds one experiment (dataset and
# training configuration): another one is refused, its checkpoints are not reused.
defaults:
  - dataset: square_table
  - training
  - _self_

results_dir: results/reproduce
report_only: false
num_workers: 1                    # collection workers when the dataset is missing
furniture_module: null            # a module (or list) imported first: the pieces it registers can be named in furniture
methods: [bc_gsa, lstm_gmm, filtered_bc, test_wo_stm, test_wo_tepo, test_wo_relabel, test, heuristic]
furniture: [square_table, stool]  # the stool is never in the training data (zero-shot)
seeds: [0, 1, 2]                  # training seeds (the heuristic: policy seeds)
ensembles: [test]                 # also deployed as one policy over all seeds (modules.ActorEnsemble);
                                  #   none with one seed
eval:
  episodes: 50                    # fixed initial states per furniture, shared by every method and seed
  state_seed: 1234
  env_seed: 0
  max_steps: null                 # episode cap (null: the env's own, which follows the piece)
return_sweep:                     # R_0 at other quantiles of each skill's segment returns than Table 1's
  method: test                    #   (policy.target_quantile), and the return input held at Table 1's R_0
  furniture: square_table
  quantiles: [0.5, 0.99, 1.0]
  held: true
noise:                            # Table 2: the vision-noise sweep (the paper's is on the square table)
  method: test
  furniture: [square_table, stool]
  levels_cm: [0.1, 0.2, 0.5, 1.0]
figures:
  tsne_episodes: 4                # TEST episodes per furniture embedded in the t-SNE
  videos: true
checkpoint_interval: 1000         # batches between trainer checkpoints of an unfinished training
threads: 1                        # torch threads (leave the other cores to the simulation)
progress: true

hydra:
  run:
    dir: ${results_dir}/hydra
  output_subdir: null
  job:
    chdir: false
