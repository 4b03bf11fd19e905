"""SCAFusion core: the camera + LiDAR 3D detector (pure PyTorch, CPU or CUDA)."""
