# expect: estimation.min_inliers: input should be greater than or equal to 5 (got 2)
estimation:
  min_inliers: 2
