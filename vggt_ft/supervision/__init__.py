"""Supervision shared below the tasks: what every task that trains or scores VGGT's own outputs (cameras, depth,
point maps, tracks) uses, written once.

- :mod:`.normalize`: ``normalize_scene``, the ground truth in frame 0's camera frame at VGGT's scale;
- :mod:`.losses`: the reference trainer's camera, depth / point (aleatoric, gradient, normal) and track terms;
- :mod:`.metrics`: pose AUC / RRA / RTA, depth AbsRel and delta, point-map accuracy / completeness after Umeyama.

A task composes these (``GeometryLoss``, ``FisheyeLoss``, ``DynamicLoss``) and imports nothing from another task.
"""
