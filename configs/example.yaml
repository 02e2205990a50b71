# An example scene config. Paths are relative to this file. `rdc config --defaults` lists every option.
# Layout of the input folder:
#   my_scene/Lidar/*.las|laz|ply|e57|pcd|xyz     the point cloud(s)
#   my_scene/Pictures/<camera>/*.jpg              photos, one folder per camera
#   my_scene/Videos/*.mp4 (+ <stem>_metadata.csv) videos; Videos/no_groundtruth/ for mapping only
input: my_scene
workspace: my_scene_workspace
output: my_scene_dataset
crs: EPSG:2154            # the projected CRS of the scan; GPS is converted to it

prepare_lidar:
  outlier_removal: local  # a tripod scan: sparse far range is not noise
  voxel_size_m: 0.01
  align_scans: true       # several tripod stations, roughly pre-registered

prepare_videos:
  lowfps: 1.0
  max_sequence_length: 1000
  save_space: false

sample_frames:
  total_frames: 300
  orientation_weight: 4.0
