"""Dynamic point tracking: a CoTracker2-style tracker on VGGT features (the paper's Table 8)."""
