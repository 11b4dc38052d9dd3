"""Downstream tasks: each ``tasks/<task>/`` brings its head(s), losses, metrics, data and a LightningModule."""
