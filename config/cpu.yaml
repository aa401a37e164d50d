# CPU profile: applied on top of a dataset's file when the device is a CPU. It cuts the ray,
# sample and iteration budgets (not the method or the loss weights) so that a 2-core machine
# runs a sequence at a few frames per second. See README "Performance".
field:
  log2_hashmap_size: 16
render:
  n_uniform: 24
  n_near_surface: 11
tracking:
  iterations: 10
  n_pixels: 256
mapping:
  iterations: 10
  first_frame_iterations: 150
  n_rays: 512
  current_frame_rays: 64
  smooth_points: 8
