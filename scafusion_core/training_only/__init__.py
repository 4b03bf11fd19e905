"""Modules used only while training (CAM, CATB). The deployed model never builds them."""
