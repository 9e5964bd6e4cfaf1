"""NaCR compute library: geometry, datasets, nerf, quality, regressor, training, localize,
refine, metrics. No Luigi in here: functions take typed arguments and frozen configs."""
