# Real drone flight shipped in ../shared/data (18 nadir images, SIMPLE_RADIAL camera).
scene:
  colmap: ../../shared/data/brighton_beach/sparse/0
  images: ../../shared/data/brighton_beach/images
  downscale: 8
  test_every: 6
partition:
  cells: [2, 1]
train:
  iterations: 1500
cluster:
  workers: 2
output: ../runs/brighton_beach
