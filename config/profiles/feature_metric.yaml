# Warping losses only, no field and no mapping: the live CPU tracker (target: 30 fps at
# 640x480 on 2 cores). Levenberg-Marquardt steps on the warping residuals refine the verified
# keypoint pose (first-order steps barely moved it); one loss evaluation then scores the frame.
# Small tensors run faster on one thread than split across two.
threads: 1
tracking:
  profile: feature_metric
  iterations: 1
  gauss_newton_iterations: 4
features:
  max_keypoints: 600
warping:
  n_patches: 128
