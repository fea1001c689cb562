"""The pose stage library: COLMAP structure-from-motion (``colmap``, the only module importing
pycolmap), the truth-free pose check (``confidence``), blurry-frame rejection (``sharpness``), the
normalised output dataset and the scores against the truth (``stage``), and its thin CLI (``cli``).
A stage library: it imports only ``pipeline.core``, never ``synth`` or ``nerf``."""

from .stage import PoseConfig, PoseError, apply_normalisation, normalisation, report_table, run_pose

__all__ = ["PoseConfig", "PoseError", "apply_normalisation", "normalisation", "report_table", "run_pose"]
