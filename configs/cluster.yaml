# A scene run on a Dask cluster (docs/guide.md, "Running on a cluster"). The per-unit work (video
# chunks to localize, frames to render, flow pairs, occlusion-mesh tiles, sequences to export) runs on
# the cluster's workers; the rest on this machine. The outputs are byte-identical to a local run.
# The workspace, the input and the output must be on a file system every worker sees, under the
# same paths. Paths are relative to this file.
input: my_scene
workspace: my_scene_workspace
output: my_scene_dataset

executor:
  kind: dask
  # A running scheduler: `dask scheduler` (it prints tcp://HOST:8786) and on each machine
  # `dask worker tcp://HOST:8786 --nworkers 16 --nthreads 1 --memory-limit 10GB`; or, on a SLURM
  # cluster, the address dask-jobqueue's SLURMCluster prints (the guide's launcher, 8 jobs).
  # Without an address, rdc starts a LocalCluster of `workers` processes on this machine.
  address: tcp://scheduler.example.org:8786

occlusion_mesh:
  memory_gb: 8          # what one tile may take: a worker's --memory-limit must hold it
  parallel_tiles: 8     # tiles cut at once, one per worker

