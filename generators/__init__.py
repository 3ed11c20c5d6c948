"""Headless synthetic-data generation from the SPHEAR model (see docs/generator.md).

``make_dataset.py`` is the command; ``launch_ray.py`` fans it out over Ray. The helpers are
pure NumPy (``config``, ``sampling``, ``labels``, ``exr``, ``outputs``) except
``blender_scene``, which drives Blender only through ``blender_addon.bridge``.
"""
