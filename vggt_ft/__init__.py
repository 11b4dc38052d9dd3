"""vggt-ft: fine-tuning VGGT for downstream tasks."""

__version__ = "0.1.0"
