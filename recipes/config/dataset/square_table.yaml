# The demonstration dataset the reproduction trains on: heuristic demonstrations on the square table
# (the stool is never in it: the tables' zero-shot furniture). Collected by recipes.collect, reused
# by recipes.train and recipes.reproduce (collected there when missing).
path: datasets/square_table
furniture: square_table
num_segments: 16000            # 8x the paper's 2,000 skill-segment trajectories (the stool needs them)
num_episodes: null             # or a number of episodes (num_segments=null)
seed: 0
max_steps: null                # episode cap (null: the task's, TaskConfig.max_steps)
vision_noise: null             # camera noise override, metres (null: the cell's default)
heuristic:                     # HeuristicConfig fields (docs/heuristics.rst)
  approach_noise: 0.006        # corrective approaches
  approach_angle_noise: 0.052
  perturb_prob: 0.3            # DART: kicked executions, the planned actions as labels
  perturb_noise: 0.006
  perturb_angle_noise: 0.05
  perturb_label: planned
  reach_miss_prob: 0.3         # descents beside the hole and the way back ("Missed descents")
task: {}                       # TaskConfig overrides of the initial-state ranges, e.g. '+dataset.task.top_y=[-0.16,-0.06]'
