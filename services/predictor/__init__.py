"""The predictor process: a pose for every odometry sample (§VII-B, Fig. 15)."""
