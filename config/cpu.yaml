# CPU profile: applied on top of a dataset's file when the device is a CPU. It cuts the ray,
# sample and iteration budgets (not the method or the loss weights) so that a 2-core machine
# runs a sequence at about 2 frames per second. See README "Performance" for what it costs.
render:
  n_uniform: 12
  n_near_surface: 11
  near_surface_range: 0.1
tracking:
  # After the Levenberg-Marquardt start (tracking.gauss_newton_iterations) three Adam iterations
  # of the hybrid losses track as well as ten (demo room: ATE 0.33 cm at 1.82 fps vs 0.74 cm at
  # 1.20 fps). The rendering profile, which has no such start, sets its own ten.
  iterations: 3
  n_pixels: 256
mapping:
  # The coarse field this budget affords moves keyframe poses away from what tracking measured:
  # with pose refinement in bundle adjustment the semireal ATE rose in five of six cases measured
  # (dev-fr2desk every 5th frame 0.118 -> 0.287 cm, fr1xyz 0.344 -> 0.477 cm) and stayed level
  # in the sixth (fast preset every 10th frame: 1.94 -> 1.93 cm; README).
  optimise_poses: false
  iterations: 10
  first_frame_iterations: 60
  n_rays: 768
  current_frame_rays: 64
  smooth_points: 8
