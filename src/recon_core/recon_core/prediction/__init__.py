"""Reconstructability prediction: point-view features, the heuristic baselines (Smith 2018,
visible-view count), and the predictor registry with its in-process engine."""
