# Export the offline dataset to another library's format (torchrl_test.data.interchange).
#   python -m recipes.export format=minari out=exports/square_table-v0       # Minari (HDF5), id square_table-v0
#   python -m recipes.export format=lerobot out=exports/square_table_lerobot # LeRobot's v3.0 layout
#   python -m recipes.export dataset.path=datasets/small format=minari out=exports/small-v0 minari.data_format=arrow
# The dataset is the `dataset` config's path (it must be a finished dataset). A previous export of
# the same format at `out` is replaced only with overwrite=true; anything else there is refused.
defaults:
  - dataset: square_table
  - _self_

format: null                 # minari | lerobot
out: null                    # the exported dataset's directory
overwrite: false
furniture_module: null       # a module (or list) imported first (the pieces it registers; an export reads none)
minari:
  dataset_id: null           # null: out's directory name, which must then read <name>-v<version>
  data_format: hdf5          # hdf5 | arrow | parquet (Minari's storage formats)
lerobot:
  fps: 10                    # info.json's frame rate (timestamp = frame_index / fps)
  robot_type: null

hydra:
  run:
    dir: outputs/export/hydra
  output_subdir: null
  job:
    chdir: false
