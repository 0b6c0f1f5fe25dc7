# Synthetic trajectories in the dataset's schema (torchrl_test.data.synthetic): no simulator, for
# quick checks of the training path (dataset=synthetic).
synthetic: true
num_episodes: 64
seed: 0
