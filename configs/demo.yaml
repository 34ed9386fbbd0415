# The built-in demo scene; `giga-orchestrate demo` (or `make demo`) creates it on first use.
scene:
  colmap: ../.demo/scene/sparse/0
  images: ../.demo/scene/images
  gt_mesh: ../.demo/scene/gt_mesh.ply
  downscale: 1
  test_every: 6
partition:
  cells: [2, 2]
train:
  iterations: 1000
cluster:
  workers: 2
output: ../runs/demo
