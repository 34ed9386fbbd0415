# Real drone flight (18 nadir photos, SIMPLE_RADIAL camera), the 800x450 copy in the repository.
# For the full 1600x900 photos, point colmap/images at ../../shared/data/brighton_beach and use
# downscale: 4 (the same training size).
scene:
  colmap: ../tests/data/brighton_beach/sparse/0
  images: ../tests/data/brighton_beach/images
  downscale: 2
  test_every: 6
  # where a held-out view looks past the flight's edge: the photos' ground continued, not one colour
  background: ground
partition:
  cells: [2, 1]
train:
  iterations: 3000
  # from the start here: the forest and grass are where it was added, and the figures in
  # docs/benchmarks.md were measured with it so (not measured from half way, the default)
  random_background: true
  random_background_from: 0.0
cluster:
  workers: 2
output: ../runs/brighton_beach
