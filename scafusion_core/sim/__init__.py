"""SCAFusion core."""
