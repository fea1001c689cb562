"""The pose stage library: COLMAP structure-from-motion (``colmap``, the only module importing
pycolmap), the truth-free pose check (``confidence``), blurry-frame rejection (``sharpness``), its
inputs (``inputs``), the normalised output dataset (``output``), the scores against the truth
(``truth``), the stage that runs them (``stage``, configured by ``config``), and the video frames
it reads (``video_frames``); its command is :mod:`pipeline.commands.pose`. A stage library: it
imports only ``pipeline.core``, never ``synth`` or ``nerf``."""

from pipeline.pose.config import PoseConfig, PoseError
from pipeline.pose.output import apply_normalisation, normalisation
from pipeline.pose.stage import report_table, run_pose

__all__ = [
    "PoseConfig",
    "PoseError",
    "apply_normalisation",
    "normalisation",
    "report_table",
    "run_pose",
]
