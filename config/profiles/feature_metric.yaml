# Warping losses only, no field and no mapping: the live CPU tracker (target: 30 fps at
# 640x480 on 2 cores). Levenberg-Marquardt steps on the warping residuals refine the verified
# keypoint pose (first-order steps barely moved it); one loss evaluation then scores the frame.
# Three steps, for the time: over 33 semireal cells four are lower in 23 and higher in 8
# (geometric mean of the ATE ratios 0.956; dev-fr2desk every 5th frame 0.084 -> 0.081 cm) at
# 1.04-1.08x the time per frame, two are worse (1.139).
# Small tensors run faster on one thread than split across two.
threads: 1
tracking:
  profile: feature_metric
  iterations: 1
  gauss_newton_iterations: 3
features:
  max_keypoints: 600
warping:
  # One set of 256 3x3 patches for the refinement and the losses (prepared once) keeps a live
  # frame within budget (28 ms median on the 2-core machine, where 5x5 refinement patches took
  # 31-34 ms): dev-fr2desk / dev-fr1xyz every 5th frame ATE 0.107 / 0.226 cm, against
  # 0.094 / 0.190 cm with 256 5x5 patches (the hybrid profile refines on 384 of those).
  n_patches: 256
  gn_patches: 256
  gn_patch_size: 3
  # Samples 2 pixels apart (each 3x3 patch spans 5x5) on a grey level low-passed at 0.7 px
  # against the aliasing of that spacing: over 33 semireal cells (9 dev, 6 fast-motion, 18 in
  # six other rooms, two of them generated after the choice) lower ATE in 24, higher in 7
  # (geometric mean of the ratios 0.85; dev-fr2desk every 5th frame 0.121 -> 0.095 cm), for
  # one blur of the grey image per frame; the README has the figures.
  patch_stride: 2
  grey_blur_px: 0.7
  # Verified keypoints (all still in the keypoint residuals) centre at most 16 of the patches;
  # the grid cells spread the other 240 over the image. Over the 33 semireal cells, against
  # keypoints first with no limit: 16 / 32 / 64 lower ATE in 22 / 21 / 25 and higher in 10 /
  # 11 / 8 (geometric mean of the ratios 0.915 / 0.914 / 0.922; dev-fr2desk every 5th frame
  # 0.095 -> 0.084 / 0.104 / 0.090 cm), at the same cost; the README has the figures.
  max_keypoint_patches: 16
