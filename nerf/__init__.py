"""nerf: Neural Radiance Fields in PyTorch (training, rendering, checkpoints)."""
