# Co-SLAM baseline: rendering losses only, no keypoint front-end. Without the warping residuals
# there is no Levenberg-Marquardt start, so the pose needs Co-SLAM's ten Adam iterations.
tracking:
  profile: rendering
  iterations: 10
